"""What each zoo network departs from the reference by (written into every model card; see
:mod:`deepmp_edge.export.models`)."""

from __future__ import annotations

__all__ = ["DEPARTURES"]

DEPARTURES = {
    "ae": "ReLU encoder/decoder as the reference; nearest-neighbour upsampling; trained on the "
    "training split only (validation for early stopping).",
    "cnn": "Conv 32/16/8 + Conv 4 as the reference but with BatchNorm and ReLU after every conv "
    "(the reference RTP CNN is linear apart from pooling); dropout 0.25; Dense 64 ReLU; linear output "
    "whose learnable bias starts at the training-split mean weights (the reference starts it at zero).",
    "cnn_residual": "The CNN trunk above; output = training-split mean weights (a constant of the "
    "graph) + network residual. Unlike the reference it never reads the sample's region label.",
    "fc": "Flatten 3072 -> Dense 256 -> 128 -> 64 (BatchNorm, ReLU, dropout 0.25) -> output: 0.83 M parameters "
    "instead of the reference's 13-layer 37.5 M stack, to keep the zoo a few MB; the output bias "
    "starts at the training-split mean weights.",
    "pointnet": "Our own PointNet (the reference never released its code): points centred and scaled "
    "by fixed workspace constants, shared MLP 3-32-64-128 (BatchNorm, ReLU; narrow to fit the CPU "
    "training budget), max pooling, Dense 64-64, output = training-split mean weights + residual.",
    "keypoint": "Architecture 'keypoint' (RTP CNN heads whose card says training.architecture keypoint; issue 11): the bottleneck plus two constant "
    "CoordConv channels (x, y in [-1, 1], inside the graph; the image preprocessing is unchanged) -> "
    "Conv 16 x 3 at 32x32, dilated 1, 2, 4 (BatchNorm, ReLU, no pooling) -> K heatmaps -> spatial soft-argmax (learned "
    "temperature) = K image keypoints (x, y) and their sin/cos features, concatenated to the Conv 32/16/8/4 "
    "trunk's 64 features before the Dense 64 layer. Keypoint 0 may be supervised during training with the "
    "demonstration's target (nipple) pixel (an auxiliary loss on training-split labels only; the network "
    "still reads only the image).",
    "endpoint": "Architecture 'endpoint' (WPP start-relative CNN heads whose card says training.architecture endpoint; issue 11): "
    "the start posture's contact position (Panda forward kinematics inside the graph) joins the dense layer's input, a second "
    "linear output of the Dense 64 layer predicts the wedge's end point (start contact + 50 mm x output, its bias started at the "
    "training split's mean motion), and 2 damped Gauss-Newton IK steps inside the graph (central-difference Jacobian, "
    "lambda 1e-4 m^2) move the predicted weights along a smoothstep ramp of the basis so the last posture's contact lies on "
    "that point (export.end_ik.EndIK); the start posture is unchanged. Its training loss is the task-space loss of the final "
    "trajectory plus the same loss of the trajectory before the IK steps.",
    "ddmp": "The CNN trunk -> 182 DMP parameters (7 goals, 7 x 25 forcing weights), scaled by the "
    "training-split mean and std of the DMP fits of the demos, trained through the linear DMP rollout "
    "(trajectory RMSE, Ridge et al. 2020) instead of the reference's parameter loss; the rollout "
    "starts from the `start` input.",
}
