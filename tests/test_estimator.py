"""The own-state EKF (controllers.estimator): it beats the raw measurement, follows the truth, wraps the heading."""

from __future__ import annotations

import numpy as np
import pytest

from controllers.estimator import EKFConfig, OwnStateEKF, wrap_angle
from formation_env.dynamics import BatchIntegrator, body_velocity, inverse_dynamics, wheel_speeds
from formation_env.params import RobotParams

DT = 0.1
STEPS = 200
BURN_IN = 20
N = 4
PARAMS = RobotParams()
NOISY = EKFConfig(position_std=0.05, heading_std=0.05, velocity_std=0.05, yaw_rate_std=0.1)


def simulate(plant: str, seed: int, steps: int = STEPS, n: int = N, x0: np.ndarray | None = None,
             inputs=None, realised=None):
    """Truth of ``n`` robots driven by random sinusoids (or ``inputs(k, t, x) -> (n, 2)``): states
    ``(steps+1, n, nx)``, commanded inputs ``(steps, n, 2)`` and true ``(v, ω)`` ``(steps+1, n, 2)``.
    ``realised(u) -> u`` maps the command to the input the plant gets (default: the command)."""
    rng = np.random.default_rng(seed)
    integ = BatchIntegrator(plant, PARAMS, DT)
    if x0 is None:
        x0 = np.zeros((n, integ.nx))
        x0[:, 0] = np.arange(n)
        x0[:, 2] = rng.uniform(-np.pi, np.pi, n)
    freq = rng.uniform(1.0, 3.0, (n, 2))
    phase = rng.uniform(0.0, 2.0 * np.pi, (n, 2))

    def sinusoids(k: int, t: float, x: np.ndarray) -> np.ndarray:
        s = np.sin(freq * t + phase)
        if plant == "dynamic":  # common and differential torque, |τ| ≤ 0.05 N·m
            common, diff = 0.04 * s[:, 0], 0.01 * s[:, 1]
            return np.stack([common + diff, common - diff], axis=1)
        return np.stack([0.25 + 0.25 * s[:, 0], s[:, 1]], axis=1)  # v ∈ [0, 0.5], ω ∈ [-1, 1]

    inputs = inputs or sinusoids
    xs, us = [x0], []
    for k in range(steps):
        u = inputs(k, k * DT, xs[-1])
        us.append(u)
        xs.append(integ.step(xs[-1], realised(u) if realised else u))
    xs, us = np.array(xs), np.array(us)
    if plant == "dynamic":
        vel = np.stack(body_velocity(xs[..., 3], xs[..., 4], PARAMS), axis=-1)
    else:  # the velocity at step k is the input realised over step k-1 (none before the first)
        applied = np.array([realised(u) for u in us]) if realised else us
        vel = np.concatenate([np.zeros((1, n, 2)), applied])
    return xs, us, vel


def measure(xs: np.ndarray, vel: np.ndarray, cfg: EKFConfig, seed: int) -> np.ndarray:
    """Noisy measurements ``[x_c, y_c, θ, v, ω]`` ``(steps+1, n, 5)``, θ wrapped to (−π, π]."""
    rng = np.random.default_rng(seed)
    z = np.concatenate([xs[..., :3], vel], axis=-1)
    z = z + rng.normal(size=z.shape) * np.sqrt(cfg.measurement_variance)
    z[..., 2] = wrap_angle(z[..., 2])
    return z


def run_filter(plant: str, cfg: EKFConfig, us: np.ndarray, z: np.ndarray):
    """Estimates ``(steps+1, n, nx)``, velocity estimates ``(steps+1, n, 2)`` and covariances."""
    ekf = OwnStateEKF(plant, PARAMS, DT, z.shape[1], cfg)
    est, vel, cov = [ekf.reset(z[0])], [ekf.velocity], [ekf.covariance]
    for k in range(us.shape[0]):
        est.append(ekf.update(us[k], z[k + 1]))
        vel.append(ekf.velocity)
        cov.append(ekf.covariance)
    return np.array(est), np.array(vel), np.array(cov)


def rms_position(a: np.ndarray, truth: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((a[BURN_IN:, :, :2] - truth[BURN_IN:, :, :2]) ** 2, axis=-1))))


def rms_heading(a: np.ndarray, truth: np.ndarray) -> float:
    return float(np.sqrt(np.mean(wrap_angle(a[BURN_IN:, :, 2] - truth[BURN_IN:, :, 2]) ** 2)))


@pytest.mark.parametrize("plant", ["dynamic", "kinematic"])
def test_estimate_beats_the_raw_measurement(plant):
    xs, us, vel = simulate(plant, seed=1)
    z = measure(xs, vel, NOISY, seed=2)
    est, _, _ = run_filter(plant, NOISY, us, z)
    assert est.shape == xs.shape
    assert rms_position(est, xs) < 0.7 * rms_position(z, xs)
    assert rms_heading(est, xs) < 0.7 * rms_heading(z, xs)


def test_dynamic_velocity_estimate_beats_the_measured_velocity():
    xs, us, vel = simulate("dynamic", seed=3)
    assert np.abs(vel[..., 0]).max() > 0.3 and np.abs(vel[..., 1]).max() > 0.3  # the robots do move and turn
    z = measure(xs, vel, NOISY, seed=4)
    _, vel_est, _ = run_filter("dynamic", NOISY, us, z)
    err = np.sqrt(np.mean((vel_est[BURN_IN:] - vel[BURN_IN:]) ** 2, axis=(0, 1)))
    raw = np.sqrt(np.mean((z[BURN_IN:, :, 3:] - vel[BURN_IN:]) ** 2, axis=(0, 1)))
    assert np.all(err < 0.7 * raw), (err, raw)


@pytest.mark.parametrize("plant", ["dynamic", "kinematic"])
def test_tiny_noise_follows_the_truth(plant):
    cfg = EKFConfig(position_std=1e-5, heading_std=1e-5, velocity_std=1e-5, yaw_rate_std=1e-5)
    xs, us, vel = simulate(plant, seed=5)
    z = measure(xs, vel, cfg, seed=6)
    est, vel_est, _ = run_filter(plant, cfg, us, z)
    assert np.abs(est[..., :2] - xs[..., :2]).max() < 5e-5
    assert np.abs(wrap_angle(est[..., 2] - xs[..., 2])).max() < 5e-5
    if plant == "dynamic":
        np.testing.assert_allclose(est[..., 3:], xs[..., 3:], atol=5e-3)  # wheel speeds [rad/s]
        np.testing.assert_allclose(vel_est, vel, atol=2e-4)


@pytest.mark.parametrize("plant", ["dynamic", "kinematic"])
def test_heading_wraps_while_turning_through_pi(plant):
    """Robots spinning at ~1 rad/s for 20 s cross ±π several times: no 2π error, θ̂ stays in (−π, π]."""
    n = 3
    if plant == "dynamic":
        x0 = np.zeros((n, 5))
        x0[:, 2] = [3.0, -3.0, np.pi]
        x0[:, 3], x0[:, 4] = wheel_speeds(np.array([0.2, 0.1, 0.0]), np.array([1.0, -1.0, 1.2]), PARAMS)
        def hold_wheel_speeds(k: int, t: float, x: np.ndarray) -> np.ndarray:  # cancel C̄Φ: keep spinning
            return np.stack(inverse_dynamics(x[:, 3], x[:, 4], 0.0, 0.0, PARAMS), axis=1)

        xs, us, vel = simulate(plant, seed=7, n=n, x0=x0, inputs=hold_wheel_speeds)
    else:
        x0 = np.array([[0.0, 0.0, 3.0], [1.0, 0.0, -3.0], [2.0, 0.0, np.pi]])
        u = np.array([[0.2, 1.0], [0.1, -1.0], [0.0, 1.2]])
        xs, us, vel = simulate(plant, seed=7, n=n, x0=x0, inputs=lambda k, t, x: u)
    assert np.all(np.ptp(xs[..., 2], axis=0) > 4 * np.pi)  # the truth (unwrapped) turns twice or more
    z = measure(xs, vel, NOISY, seed=8)
    est, _, _ = run_filter(plant, NOISY, us, z)
    assert np.all(est[..., 2] > -np.pi) and np.all(est[..., 2] <= np.pi)
    assert np.abs(wrap_angle(est[..., 2] - xs[..., 2])).max() < 0.15
    assert rms_heading(est, xs) < 0.7 * rms_heading(z, xs)
    # The heading measurement's convention does not matter: adding whole turns changes nothing.
    turns = np.random.default_rng(9).integers(-3, 4, z.shape[:2])
    shifted = z.copy()
    shifted[..., 2] += 2 * np.pi * turns
    np.testing.assert_allclose(run_filter(plant, NOISY, us, shifted)[0], est, atol=1e-9)


def test_wrap_angle_range():
    a = wrap_angle(np.array([np.pi, -np.pi, 3 * np.pi, -1e-20, 0.0, 7.0, -7.0]))
    np.testing.assert_allclose(a, [np.pi, np.pi, np.pi, -1e-20, 0.0, 7.0 - 2 * np.pi, -7.0 + 2 * np.pi],
                               atol=1e-12)
    assert np.all(a > -np.pi) and np.all(a <= np.pi)


@pytest.mark.parametrize("plant", ["dynamic", "kinematic"])
def test_batch_equals_robots_filtered_one_by_one(plant):
    xs, us, vel = simulate(plant, seed=10, steps=30, n=3)
    z = measure(xs, vel, NOISY, seed=11)
    est, _, cov = run_filter(plant, NOISY, us, z)
    for i in range(3):
        one, _, one_cov = run_filter(plant, NOISY, us[:, i:i + 1], z[:, i:i + 1])
        np.testing.assert_allclose(one[:, 0], est[:, i], rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(one_cov[:, 0], cov[:, i], rtol=1e-10, atol=1e-15)


@pytest.mark.parametrize("plant", ["dynamic", "kinematic"])
def test_covariance_is_symmetric_positive_and_not_overconfident(plant):
    xs, us, vel = simulate(plant, seed=12)
    z = measure(xs, vel, NOISY, seed=13)
    est, _, cov = run_filter(plant, NOISY, us, z)
    np.testing.assert_array_equal(cov, cov.transpose(0, 1, 3, 2))
    assert np.linalg.eigvalsh(cov).min() > 0
    err = est - xs
    err[..., 2] = wrap_angle(err[..., 2])
    nees = np.einsum("kni,knij,knj->kn", err, np.linalg.inv(cov), err)[BURN_IN:]
    assert nees.mean() < 2.0 * xs.shape[-1]  # the reported uncertainty covers the error


def test_kinematic_fuses_the_measured_velocity_when_the_command_is_not_realised():
    """The plant realises only 70 % of the commanded (v, ω) (slip): trusting the command drifts, fusing
    the measured velocity (command_*_std > 0) follows the truth."""
    def slip(u: np.ndarray) -> np.ndarray:
        return 0.7 * u

    xs, us, vel = simulate("kinematic", seed=14, realised=slip)
    z = measure(xs, vel, NOISY, seed=15)
    trusting = EKFConfig(0.05, 0.05, 0.05, 0.1, command_speed_std=0.0, command_yaw_rate_std=0.0)
    fusing = EKFConfig(0.05, 0.05, 0.05, 0.1, command_speed_std=0.3, command_yaw_rate_std=0.5)
    est_t, vel_t, _ = run_filter("kinematic", trusting, us, z)
    est_f, vel_f, _ = run_filter("kinematic", fusing, us, z)
    np.testing.assert_array_equal(vel_t[1:], us)  # the command, measured velocity ignored
    assert rms_position(est_f, xs) < 0.7 * rms_position(est_t, xs)
    assert rms_position(est_f, xs) < 0.7 * rms_position(z, xs)
    v_err = np.sqrt(np.mean((vel_f[BURN_IN:] - vel[BURN_IN:]) ** 2, axis=(0, 1)))
    cmd_err = np.sqrt(np.mean((us[BURN_IN - 1:] - vel[BURN_IN:]) ** 2, axis=(0, 1)))
    assert np.all(v_err < 0.7 * cmd_err)


def test_bad_config_is_rejected():
    with pytest.raises(ValueError, match=r"EKFConfig\.position_std must be a positive finite number, got -0\.1"):
        EKFConfig(position_std=-0.1, heading_std=0.1, velocity_std=0.1, yaw_rate_std=0.1)
    with pytest.raises(ValueError, match=r"EKFConfig\.yaw_rate_std must be a positive finite number, got 0"):
        EKFConfig(0.1, 0.1, 0.1, 0)
    with pytest.raises(ValueError, match=r"EKFConfig\.heading_std .*got nan"):
        EKFConfig(0.1, float("nan"), 0.1, 0.1)
    with pytest.raises(ValueError, match=r"EKFConfig\.process_heading_std must be a non-negative finite"):
        EKFConfig(0.1, 0.1, 0.1, 0.1, process_heading_std=-1e-3)
    with pytest.raises(ValueError, match=r"EKFConfig\.command_speed_std .*got inf"):
        EKFConfig(0.1, 0.1, 0.1, 0.1, command_speed_std=float("inf"))
    with pytest.raises(ValueError, match=r"EKFConfig\.velocity_std .*got True"):
        EKFConfig(0.1, 0.1, True, 0.1)
    assert EKFConfig(0.1, 0.1, 0.1, 0.1, process_wheel_speed_std=0).process_wheel_speed_std == 0.0


def test_bad_construction_is_rejected():
    with pytest.raises(ValueError, match=r"plant must be one of 'dynamic', 'kinematic', got 'hover'"):
        OwnStateEKF("hover", PARAMS, DT, 2, NOISY)
    with pytest.raises(ValueError, match=r"OwnStateEKF\.dt must be a positive finite number, got -0\.1"):
        OwnStateEKF("kinematic", PARAMS, -0.1, 2, NOISY)
    with pytest.raises(ValueError, match=r"OwnStateEKF\.n must be an integer >= 1, got 0"):
        OwnStateEKF("kinematic", PARAMS, DT, 0, NOISY)
    with pytest.raises(ValueError, match=r"OwnStateEKF\.config must be an EKFConfig, got dict"):
        OwnStateEKF("kinematic", PARAMS, DT, 2, {"position_std": 0.1})
    with pytest.raises(ValueError, match=r"OwnStateEKF\.params must be a RobotParams"):
        OwnStateEKF("kinematic", None, DT, 2, NOISY)


@pytest.mark.parametrize("plant", ["dynamic", "kinematic"])
def test_bad_measurements_and_inputs_are_rejected(plant):
    ekf = OwnStateEKF(plant, PARAMS, DT, 2, NOISY)
    z = np.zeros((2, 5))
    with pytest.raises(RuntimeError, match="before reset"):
        ekf.update(np.zeros((2, 2)), z)
    with pytest.raises(RuntimeError, match="before reset"):
        ekf.state
    with pytest.raises(ValueError,
                       match=r"(?s)OwnStateEKF\.z0 must be a finite real array of shape 2×5.*\(shape \(2, 3\)\)"):
        ekf.reset(np.zeros((2, 3)))
    with pytest.raises(ValueError, match=r"(?s)OwnStateEKF\.z0 .*\(shape \(5,\)\)"):
        ekf.reset(np.zeros(5))
    ekf.reset(z)
    before = ekf.state, ekf.covariance
    with pytest.raises(ValueError,
                       match=r"(?s)OwnStateEKF\.u must be a finite real array of shape 2×2.*\(shape \(3, 2\)\)"):
        ekf.update(np.zeros((3, 2)), z)
    bad_u = np.zeros((2, 2))
    bad_u[1, 0] = np.nan
    with pytest.raises(ValueError, match=r"(?s)OwnStateEKF\.u .*\(NaN or inf\)"):
        ekf.update(bad_u, z)
    bad_z = z.copy()
    bad_z[0, 2] = np.inf
    with pytest.raises(ValueError, match=r"(?s)OwnStateEKF\.z .*\(NaN or inf\)"):
        ekf.update(np.zeros((2, 2)), bad_z)
    with pytest.raises(ValueError, match=r"(?s)OwnStateEKF\.z .*shape 2×5"):
        ekf.update(np.zeros((2, 2)), np.zeros((2, 4)))
    with pytest.raises(ValueError, match=r"OwnStateEKF\.u must be real numbers"):
        ekf.update("fast", z)
    # A rejected call leaves the filter as it was.
    np.testing.assert_array_equal(ekf.state, before[0])
    np.testing.assert_array_equal(ekf.covariance, before[1])
    assert ekf.update(np.zeros((2, 2)), z).shape == (2, ekf.nx)


def test_reset_maps_the_measured_velocity_to_wheel_speeds():
    ekf = OwnStateEKF("dynamic", PARAMS, DT, 2, NOISY)
    z0 = np.array([[1.0, 2.0, 4.0, 0.3, -0.5], [0.0, 0.0, -np.pi, 0.0, 0.0]])
    x = ekf.reset(z0)
    np.testing.assert_allclose(x[:, 3:], np.stack(wheel_speeds(z0[:, 3], z0[:, 4], PARAMS), axis=1))
    np.testing.assert_allclose(x[:, 2], [4.0 - 2 * np.pi, np.pi])
    np.testing.assert_allclose(ekf.velocity, z0[:, 3:])
    # The wheel-speed covariance maps back to the measured (v, ω) variances.
    p = PARAMS
    Jv = np.array([[p.r / 2, p.r / 2], [p.r / (2 * p.b), -p.r / (2 * p.b)]])
    np.testing.assert_allclose(Jv @ ekf.covariance[0, 3:, 3:] @ Jv.T, np.diag(NOISY.measurement_variance[3:]),
                               atol=1e-15)
