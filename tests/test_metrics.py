"""sne.metrics against hand-computed values."""
import numpy as np
import pytest

from sne import metrics


def test_angle_errors_hand_values():
    gt = np.array([[0, 0, 1], [0, 0, 1], [0, 0, 1], [0, 0, 1], [1, 0, 0], [0, 1, 0]], dtype=float)
    pred = np.array([[0, 0, 5], [0, 0, -1], [1, 0, 0], [1, 0, 1], [-1, 1, 0], [0, np.sqrt(3), 1]])
    err = metrics.angle_errors_deg(pred, gt)
    np.testing.assert_allclose(err, [0, 0, 90, 45, 45, 30], atol=1e-6)
    assert err.dtype == np.float64


def test_sign_flip_is_zero_and_symmetric():
    rng = np.random.default_rng(0)
    a = rng.standard_normal((100, 3))
    b = rng.standard_normal((100, 3))
    np.testing.assert_allclose(metrics.angle_errors_deg(a, -a), 0, atol=1e-5)
    np.testing.assert_allclose(metrics.angle_errors_deg(a, b), metrics.angle_errors_deg(b, -a), atol=1e-9)
    e = metrics.angle_errors_deg(a, b)
    assert np.all((e >= 0) & (e <= 90))
    # reference: acos of |cos| computed another way
    ref = np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), np.abs(np.sum(a * b, axis=1))))
    np.testing.assert_allclose(e, ref, atol=1e-5)


def test_zero_and_nonfinite_vectors_score_90():
    gt = np.array([[0, 0, 1.0]] * 3)
    pred = np.array([[0, 0, 0], [np.nan, 0, 1], [np.inf, 0, 0]])
    np.testing.assert_allclose(metrics.angle_errors_deg(pred, gt), 90)
    np.testing.assert_allclose(metrics.angle_errors_deg(gt, pred), 90)


def test_float32_near_parallel_clipped():
    v = np.array([[0.6, 0.8, 0.0]], dtype=np.float32)
    assert metrics.angle_errors_deg(v, v * 3)[0] == pytest.approx(0.0, abs=1e-3)


def test_rmse():
    gt = np.array([[0, 0, 1.0]] * 4)
    pred = np.array([[0, 0, 1], [1, 0, 0], [1, 0, 1], [0, 0, -1.0]])  # 0, 90, 45, 0
    assert metrics.rmse_deg(pred, gt) == pytest.approx(np.sqrt((90**2 + 45**2) / 4))
    with pytest.raises(ValueError):
        metrics.rmse_deg(np.zeros((0, 3)), np.zeros((0, 3)))


def test_shape_validation():
    with pytest.raises(ValueError, match="pred"):
        metrics.angle_errors_deg(np.zeros((3, 2)), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="same shape"):
        metrics.angle_errors_deg(np.ones((3, 3)), np.ones((4, 3)))


def test_pgp():
    err = np.array([0.0, 1.0, 5.0, 5.0, 10.0, 29.5, 45.0, 90.0])
    curve = metrics.pgp(err)
    assert curve.shape == (31,)
    assert curve[0] == 0  # strictly below 0
    assert curve[1] == pytest.approx(1 / 8)
    assert curve[5] == pytest.approx(2 / 8)
    assert curve[6] == pytest.approx(4 / 8)
    assert curve[11] == pytest.approx(5 / 8)
    assert curve[30] == pytest.approx(6 / 8)
    assert np.all(np.diff(curve) >= 0)
    np.testing.assert_allclose(metrics.pgp(err, [100]), [1.0])
    with pytest.raises(ValueError):
        metrics.pgp([])


def test_categories_and_average():
    assert list(metrics.CATEGORIES) == ["testset_no_noise", "testset_low_noise", "testset_med_noise",
                                        "testset_high_noise", "testset_vardensity_striped",
                                        "testset_vardensity_gradient"]
    assert list(metrics.CATEGORIES.values()) == ["No noise", "Low noise", "Med noise", "High noise",
                                                 "Stripes", "Gradient"]
    assert metrics.average_over_categories({"testset_no_noise": 2.0, "testset_high_noise": 4.0,
                                            "my_list": 100.0}) == pytest.approx(3.0)
    assert metrics.average_over_categories({"my_list": 1.0}) is None
