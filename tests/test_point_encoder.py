"""The multi-stage point encoder against a PyTorch iDP3-style encoder."""

import jax
import numpy as np
import pytest
import torch
from torch import nn

from pointvla_jax.models.point_encoder import MultiStagePointEncoder


class TorchMultiStage(nn.Module):
    """iDP3's multi-stage PointNet as Conv1d(k=1) layers (the layout of its PyTorch code)."""

    def __init__(self, in_dim, hidden, out, stages):
        super().__init__()
        self.conv_in = nn.Conv1d(in_dim, hidden, 1)
        self.layers = nn.ModuleList([nn.Conv1d(hidden, hidden, 1) for _ in range(stages)])
        self.global_layers = nn.ModuleList([nn.Conv1d(2 * hidden, hidden, 1) for _ in range(stages)])
        self.conv_out = nn.Conv1d(hidden * stages, out, 1)

    def forward(self, points):
        y = torch.relu(self.conv_in(points.transpose(1, 2)))
        features = []
        for layer, global_layer in zip(self.layers, self.global_layers):
            y = torch.relu(layer(y))
            y = torch.relu(global_layer(torch.cat([y, y.max(-1, keepdim=True).values.expand_as(y)], 1)))
            features.append(y)
        return self.conv_out(torch.cat(features, 1)).max(-1).values


def params_from_conv1d(module: TorchMultiStage) -> dict:
    dense = lambda conv: {"kernel": conv.weight.detach().numpy()[:, :, 0].T, "bias": conv.bias.detach().numpy()}
    params = {"conv_in": dense(module.conv_in), "conv_out": dense(module.conv_out)}
    for i, (layer, global_layer) in enumerate(zip(module.layers, module.global_layers)):
        params[f"layers_{i}"], params[f"global_layers_{i}"] = dense(layer), dense(global_layer)
    return params


@pytest.mark.parametrize("in_dim", [3, 6])
def test_encoder_matches_idp3_layout(in_dim):
    torch.manual_seed(in_dim)
    reference = TorchMultiStage(in_dim, 32, 24, 4)
    points = np.random.default_rng(0).normal(size=(2, 200, in_dim)).astype(np.float32)
    with torch.no_grad():
        expected = reference(torch.from_numpy(points)).numpy()
    ours = MultiStagePointEncoder(32, 24, 4).apply({"params": params_from_conv1d(reference)}, points)
    np.testing.assert_allclose(np.asarray(ours), expected, rtol=1e-5, atol=1e-5)


def test_encoder_ignores_masked_points():
    encoder = MultiStagePointEncoder(16, 8, 2)
    points = np.random.default_rng(1).normal(size=(2, 50, 3)).astype(np.float32)
    params = encoder.init(jax.random.PRNGKey(0), points)["params"]
    mask = np.zeros((2, 50), bool)
    mask[:, :30] = True
    garbage = points.copy()
    garbage[:, 30:] = 1e3
    masked = encoder.apply({"params": params}, garbage, mask)
    np.testing.assert_allclose(masked, encoder.apply({"params": params}, points[:, :30]), rtol=1e-6)
    empty = encoder.apply({"params": params}, points, np.zeros((2, 50), bool))
    np.testing.assert_array_equal(empty, np.zeros((2, 8)))
