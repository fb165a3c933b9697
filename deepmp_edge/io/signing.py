"""Ed25519 signatures of a zoo manifest: who vouches for the models a plan is made with.

A zoo folder holds ``manifest.json`` (every model file's sha256, its OOD threshold, camera pose,
ProMP config, ...) and beside it ``manifest.sig.json``::

    {"format": 1, "algorithm": "Ed25519", "key_id": "<16 hex>", "public_key": "<base64, 32 bytes>",
     "signature": "<base64, 64 bytes>"}

The signature covers the manifest's exact bytes, so changing any card (a threshold, a pose, a
model swapped together with its sha256) breaks it; the model files themselves are covered
through their sha256 in the manifest (checked by :func:`deepmp_edge.io.zoo.load_model`).

A manifest is trusted when it is signed by one of the trusted keys: the project's key
(:data:`PROJECT_PUBLIC_KEY`, shipped in this module; it signs the committed zoo) and the
lab keys named by ``DEEPMP_EDGE_ZOO_KEY`` (:data:`ZOO_KEY_ENV`: public-key files or base64 keys,
separated by ``os.pathsep``) or passed explicitly. A lab makes a key pair with
``deepmp-edge zoo keygen`` and signs its zoo with ``deepmp-edge zoo sign --key KEYFILE``.

Keys on disk: private keys as PKCS#8 PEM (``openssl genpkey -algorithm ed25519`` writes the
same), public keys as SubjectPublicKeyInfo PEM or the raw 32 bytes in base64 (one line).
The library is ``cryptography`` (pyca).
"""

from __future__ import annotations

import base64
import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

# ``cryptography.hazmat.primitives.serialization`` (PEM keys: its import pulls in the SSH and
# PKCS#12 formats, ~25-50 ms of every cold plan here) is imported only by the functions that read
# or write PEM; checking a manifest's signature needs the raw keys only.

from deepmp_edge.core.errors import InputError, Refusal
from deepmp_edge.io.files import write_json

__all__ = [
    "PROJECT_PUBLIC_KEY",
    "ZOO_KEY_ENV",
    "SIGNING_KEY_ENV",
    "SIGNATURE_FILE",
    "SIGNATURE_FORMAT",
    "UntrustedZooError",
    "Signature",
    "key_id",
    "public_key_b64",
    "load_private_key",
    "load_public_key",
    "trusted_keys",
    "generate_key",
    "sign_bytes",
    "sign_manifest",
    "check_manifest_signature",
]

#: The project's public key (base64 of the raw 32 bytes): it signs the committed ``zoo/``. Its
#: private key is kept outside the repository.
PROJECT_PUBLIC_KEY = "a/4gKiN8yXAwQtn9SwqNQV1DIbqWlwlHva1xbO/WQBQ="
#: Environment variable naming the lab's trusted public key(s), ``os.pathsep``-separated.
ZOO_KEY_ENV = "DEEPMP_EDGE_ZOO_KEY"
#: Environment variable naming a private-key file ``export`` signs the zoos it writes with.
SIGNING_KEY_ENV = "DEEPMP_EDGE_ZOO_SIGNING_KEY"
SIGNATURE_FILE = "manifest.sig.json"
SIGNATURE_FORMAT = 1


class UntrustedZooError(Refusal):
    """A zoo manifest is unsigned, signed by an untrusted key, or does not match its signature."""


@dataclass(frozen=True)
class Signature:
    """A checked signature: which trusted key signed the manifest.

    Attributes
    ----------
    key_id : str
        First 16 hex digits of the sha256 of the raw public key.
    project : bool
        Signed by the project's key (the committed zoo).
    """

    key_id: str
    project: bool


def _raw(pub: Ed25519PublicKey) -> bytes:
    """The raw 32-byte public key (``public_bytes(Encoding.Raw, PublicFormat.Raw)``)."""
    return pub.public_bytes_raw()


def key_id(pub: Ed25519PublicKey) -> str:
    """First 16 hex digits of the sha256 of the raw 32-byte public key."""
    return hashlib.sha256(_raw(pub)).hexdigest()[:16]


def public_key_b64(pub: Ed25519PublicKey) -> str:
    """The raw public key in base64 (the one-line public-key file format)."""
    return base64.b64encode(_raw(pub)).decode()


def _pub_from_b64(text: str, where: str) -> Ed25519PublicKey:
    try:
        raw = base64.b64decode(text.strip(), validate=True)
        return Ed25519PublicKey.from_public_bytes(raw)
    except ValueError:
        raise InputError(f"{where}: not an Ed25519 public key (base64 of 32 bytes or a PEM file)") from None


def load_public_key(spec: str | Path) -> Ed25519PublicKey:
    """A public key from a file (PEM or one base64 line) or a base64 string itself.

    Raises
    ------
    InputError
        Neither a readable key file nor a base64 Ed25519 key.
    """
    path = Path(spec)
    try:
        is_file = path.is_file()
    except OSError:  # a base64 string too long to be a file name
        is_file = False
    if not is_file:
        if os.sep in str(spec) and not str(spec).endswith("="):
            raise InputError(f"{spec}: no such public-key file")
        return _pub_from_b64(str(spec), "public key")
    data = path.read_bytes()
    if data.lstrip().startswith(b"-----BEGIN"):
        from cryptography.hazmat.primitives import serialization

        try:
            key = serialization.load_pem_public_key(data)
        except ValueError as exc:
            raise InputError(f"{path}: unreadable PEM public key ({exc})") from None
        if not isinstance(key, Ed25519PublicKey):
            raise InputError(f"{path}: not an Ed25519 public key ({type(key).__name__})")
        return key
    return _pub_from_b64(data.decode(errors="replace"), str(path))


def load_private_key(path: str | Path) -> Ed25519PrivateKey:
    """An Ed25519 private key from a PKCS#8 PEM file (unencrypted).

    Raises
    ------
    InputError
        Missing, unreadable, encrypted or not an Ed25519 key.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise InputError(f"{path}: cannot read the private key ({exc.strerror or exc})") from None
    from cryptography.hazmat.primitives import serialization

    try:
        key = serialization.load_pem_private_key(data, password=None)
    except (ValueError, TypeError) as exc:
        raise InputError(f"{path}: not an unencrypted PEM private key ({exc})") from None
    if not isinstance(key, Ed25519PrivateKey):
        raise InputError(f"{path}: not an Ed25519 private key ({type(key).__name__})")
    return key


def generate_key(path: str | Path) -> tuple[Path, Path]:
    """Write a new key pair: ``path`` (private, PKCS#8 PEM, mode 0600) and ``path.pub`` (base64).

    Refuses to overwrite an existing file (an :class:`InputError`).
    """
    path = Path(path)
    pub_path = path.with_name(path.name + ".pub")
    for p in (path, pub_path):
        if p.exists():
            raise InputError(f"{p}: exists (not overwritten)")
    from cryptography.hazmat.primitives import serialization

    key = Ed25519PrivateKey.generate()
    pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(pem)
    pub_path.write_text(public_key_b64(key.public_key()) + "\n")
    return path, pub_path


def trusted_keys(extra: Iterable[str | Path] = (), env: bool = True) -> list[Ed25519PublicKey]:
    """The trusted public keys: the project's, those in ``$DEEPMP_EDGE_ZOO_KEY``, and ``extra``."""
    specs: list[str | Path] = [PROJECT_PUBLIC_KEY]
    if env and os.environ.get(ZOO_KEY_ENV):
        specs += [s for s in os.environ[ZOO_KEY_ENV].split(os.pathsep) if s.strip()]
    specs += [s for s in extra if s is not None and str(s).strip()]
    return [load_public_key(s) for s in specs]


def sign_bytes(data: bytes, key: Ed25519PrivateKey) -> dict:
    """The signature document (the content of ``manifest.sig.json``) of ``data``."""
    pub = key.public_key()
    return {
        "format": SIGNATURE_FORMAT,
        "algorithm": "Ed25519",
        "key_id": key_id(pub),
        "public_key": public_key_b64(pub),
        "signature": base64.b64encode(key.sign(data)).decode(),
    }


def sign_manifest(zoo_dir: str | Path, key: Ed25519PrivateKey | str | Path) -> Path:
    """Sign ``zoo_dir/manifest.json`` with ``key`` (a key or a PEM file); write ``manifest.sig.json``.

    Returns the signature file's path. The file is written atomically.
    """
    if not isinstance(key, Ed25519PrivateKey):
        key = load_private_key(key)
    zoo_dir = Path(zoo_dir)
    manifest = zoo_dir / "manifest.json"
    try:
        data = manifest.read_bytes()
    except OSError as exc:
        raise InputError(f"{manifest}: cannot read the manifest ({exc.strerror or exc})") from None
    out = zoo_dir / SIGNATURE_FILE
    return write_json(out, sign_bytes(data, key))


def check_manifest_signature(
    zoo_dir: str | Path, data: bytes | None = None, keys: Iterable[Ed25519PublicKey] | None = None
) -> Signature:
    """Check that ``zoo_dir/manifest.json`` (or ``data``, its bytes) is signed by a trusted key.

    Parameters
    ----------
    keys : public keys to trust (default :func:`trusted_keys`: the project's and the lab's)

    Raises
    ------
    UntrustedZooError
        No signature file, a malformed one, a key that is not trusted, or a signature that does
        not match the manifest's bytes (the manifest was changed after signing).
    """
    zoo_dir = Path(zoo_dir)
    sig_path = zoo_dir / SIGNATURE_FILE
    if data is None:
        data = (zoo_dir / "manifest.json").read_bytes()
    try:
        doc = json.loads(sig_path.read_text())
    except FileNotFoundError:
        raise UntrustedZooError(
            f"{zoo_dir / 'manifest.json'}: unsigned zoo (no {SIGNATURE_FILE}); sign it with "
            f"`deepmp-edge zoo sign --key KEYFILE` and trust the key with ${ZOO_KEY_ENV}"
        ) from None
    except (OSError, ValueError) as exc:
        raise UntrustedZooError(f"{sig_path}: unreadable signature ({exc})") from None
    if not isinstance(doc, dict) or doc.get("format") != SIGNATURE_FORMAT or doc.get("algorithm") != "Ed25519":
        raise UntrustedZooError(f"{sig_path}: expected an Ed25519 signature of format {SIGNATURE_FORMAT}")
    try:
        signature = base64.b64decode(str(doc.get("signature", "")), validate=True)
        signer = Ed25519PublicKey.from_public_bytes(base64.b64decode(str(doc.get("public_key", "")), validate=True))
    except ValueError:
        raise UntrustedZooError(f"{sig_path}: malformed signature or public key") from None
    keys = trusted_keys() if keys is None else list(keys)
    project = _raw(load_public_key(PROJECT_PUBLIC_KEY))
    match = [k for k in keys if _raw(k) == _raw(signer)]
    if not match:
        raise UntrustedZooError(
            f"{sig_path}: signed by key {key_id(signer)}, which is not trusted "
            f"(trusted: {', '.join(key_id(k) for k in keys) or 'none'}; add a lab key with ${ZOO_KEY_ENV})"
        )
    try:
        match[0].verify(signature, data)
    except InvalidSignature:
        raise UntrustedZooError(
            f"{zoo_dir / 'manifest.json'}: does not match its signature by key {key_id(signer)} "
            "(changed after signing: tampered, or re-sign it)"
        ) from None
    return Signature(key_id(signer), _raw(signer) == project)
