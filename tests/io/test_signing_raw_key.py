"""The manifest check reads raw public keys without cryptography's serialization module (io/signing._raw)."""

from __future__ import annotations

import subprocess
import sys

from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from deepmp_edge.io import signing


def test_raw_is_the_raw_public_bytes():
    for _ in range(5):
        pub = Ed25519PrivateKey.generate().public_key()
        assert signing._raw(pub) == pub.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    project = signing.load_public_key(signing.PROJECT_PUBLIC_KEY)
    assert len(signing._raw(project)) == 32 and signing.key_id(project) == signing.key_id(project)


def test_checking_the_committed_zoo_does_not_import_serialization():
    code = ("import sys; from deepmp_edge.io import zoo; zoo.load_manifest(zoo.ZOO_DIR); "
            "print('cryptography.hazmat.primitives.serialization' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
