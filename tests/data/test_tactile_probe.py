"""The tactile decodability probe's two pieces on synthetic fields: the field summary reads a twist's sign
and the pads' net shear, and the ridge R² is ~1 for a linear signal and ~0 for none (no MJX)."""

import numpy as np

from experiments.probes.tactile_decodability import field_features, ridge_r2


def _field(n, twist, net):
    """[n, 2, 12, 16, 3] fields: a uniform imprint, shear = net + twist · ẑ × r on both pads."""
    v, u = np.meshgrid(np.linspace(-1, 1, 12), np.linspace(-1, 1, 16), indexing="ij")
    f = np.zeros((n, 2, 12, 16, 3))
    f[..., 0] = 0.1
    f[..., 1] = net[:, None, None, None, 0] - twist[:, None, None, None] * v
    f[..., 2] = net[:, None, None, None, 1] + twist[:, None, None, None] * u
    return f


def test_field_features_read_twist_and_net_shear():
    twist = np.array([-0.02, 0.0, 0.03])
    net = np.array([[0.01, -0.04], [0.0, 0.02], [-0.03, 0.0]])
    f = field_features(_field(3, twist, net)).reshape(3, 2, 9)
    np.testing.assert_allclose(f[:, 0, 0], net[:, 0], atol=1e-9)
    np.testing.assert_allclose(f[:, 0, 1], net[:, 1], atol=1e-9)
    assert np.sign(f[0, 0, 5]) == -1 and abs(f[1, 0, 5]) < 1e-9 and np.sign(f[2, 0, 5]) == 1


def test_ridge_r2_separates_signal_from_noise():
    rng = np.random.default_rng(0)
    n = 200
    offsets = rng.uniform(-3, 3, (n, 2))
    twist = 0.01 * offsets[:, 0] + 1e-4 * rng.normal(size=n)
    net = np.stack([0.005 * offsets[:, 1], np.full(n, 0.04)], axis=1) + 1e-4 * rng.normal(size=(n, 2))
    signal = ridge_r2(field_features(_field(n, twist, net)), offsets, 150)
    assert signal["r2_min"] > 0.95
    noise = ridge_r2(rng.normal(size=(n, 18)), offsets, 150)
    assert noise["r2_min"] < 0.2
