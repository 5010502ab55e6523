import dataclasses

import math

import numpy as np
import pytest

from companion.core.prediction import PlatformPredictor, PredictionConfig

PAPER = PredictionConfig()
DEFAULT = PredictionConfig(q_model="white_noise", q=0.5, r=0.01, gate_sigma=4.0, reset_after_s=1.0)


def feed_line(pred, v=(0.5, 0.0), seconds=10.0, rate=30.0, noise=0.05, seed=0, t0=0.0):
    rng = np.random.default_rng(seed)
    t = t0
    for _ in range(int(seconds * rate)):
        t += 1 / rate
        pred.update(t, (v[0] * t + noise * rng.standard_normal(), v[1] * t + noise * rng.standard_normal()))
    return t


@pytest.mark.parametrize("config", [PAPER, DEFAULT], ids=["paper", "default"])
def test_converges_on_a_point_moving_at_constant_velocity(config):
    pred = PlatformPredictor(config)
    t = feed_line(pred, v=(0.5, -0.2))
    est = pred.estimate(t)
    assert est.v_world[0] == pytest.approx(0.5, abs=0.1)
    assert est.v_world[1] == pytest.approx(-0.2, abs=0.1)
    assert est.p_world[0] == pytest.approx(0.5 * t, abs=0.1)


def test_paper_path_has_current_and_one_point_0_1_s_ahead():
    pred = PlatformPredictor(PAPER)
    t = feed_line(pred, noise=0.0)
    est = pred.estimate(t)
    assert len(est.path_world) == 2
    assert est.target_world[0] - est.path_world[0][0] == pytest.approx(0.05, abs=0.005)   # 0.5 m/s * 0.1 s


def test_default_is_smoother_than_the_paper_on_noisy_measurements():
    errs = {}
    for name, cfg in (("paper", PAPER), ("default", DEFAULT)):
        pred = PlatformPredictor(cfg)
        rng = np.random.default_rng(1)
        e = []
        for k in range(600):
            t = k / 60
            pred.update(t, (0.5 * t + 0.1 * rng.standard_normal(), 0.1 * rng.standard_normal()))
            if k > 120:
                e.append(pred.estimate(t).p_world[0] - 0.5 * t)
        errs[name] = float(np.sqrt(np.mean(np.square(e))))
    assert errs["default"] < 0.7 * errs["paper"]


def test_gating_rejects_an_outlier():
    pred = PlatformPredictor(DEFAULT)
    t = feed_line(pred, noise=0.02)
    assert not pred.update(t + 0.03, (100.0, 100.0))
    assert pred.rejected == 1
    assert pred.estimate(t + 0.03).p_world[0] == pytest.approx(0.5 * (t + 0.03), abs=0.1)


def test_an_estimate_locked_out_by_its_own_gate_starts_again_from_the_measurements():
    # The 4 m/s line (lockstep, seed 1): re-acquired from a clipped deck during the takeoff, the filter started
    # from an outlier and ran backwards at 1.3 m/s while the deck drove on at 4; its gate then refused every
    # measurement of the deck for 2 s, and the UAV chased the estimate away from it.
    outcomes = {}
    for reset_s in (0.0, 0.3):
        pred = PlatformPredictor(dataclasses.replace(DEFAULT, gate_reset_s=reset_s))
        for t, n in ((0.0, 0.0), (0.05, -0.38), (0.10, 0.22)):     # the trace's first three, the second off
            pred.update(t, (n, 0.0))
        t, accepted_after = 0.10, None
        while t < 2.0:
            t += 1 / 60
            if pred.update(t, (0.4 + 4.0 * t, 0.0)) and accepted_after is None:
                accepted_after = t
        outcomes[reset_s] = (pred.estimate(t), accepted_after, pred.gate_resets)
    locked, _, _ = outcomes[0.0]
    assert abs(locked.p_world[0] - 8.4) > 5.0           # without: still locked out after 2 s
    est, accepted_after, resets = outcomes[0.3]
    assert resets >= 1 and accepted_after < 0.5
    assert est.p_world[0] == pytest.approx(8.4, abs=0.1) and est.v_world[0] == pytest.approx(4.0, abs=0.2)


def test_a_single_outlier_does_not_reset_the_estimate():
    pred = PlatformPredictor(dataclasses.replace(DEFAULT, gate_reset_s=0.3))
    t = feed_line(pred, noise=0.02)
    assert not pred.update(t + 0.03, (100.0, 100.0))
    t = feed_line(pred, noise=0.02, seconds=1.0, t0=t + 0.03)
    assert pred.gate_resets == 0 and pred.estimate(t).p_world[0] == pytest.approx(0.5 * t, abs=0.1)


def test_a_negative_gate_reset_time_is_refused():
    with pytest.raises(ValueError, match="gate_reset_s"):
        PredictionConfig(gate_reset_s=-1.0)


def test_reset_after_a_long_gap_starts_from_the_new_measurement():
    pred = PlatformPredictor(DEFAULT)
    t = feed_line(pred, noise=0.0)
    pred.update(t + 3.0, (50.0, 50.0))      # far beyond the gate: accepted only because of the reset
    assert pred.estimate(t + 3.0).p_world == pytest.approx((50.0, 50.0))


def test_estimate_propagates_to_the_asked_time():
    pred = PlatformPredictor(PAPER)
    t = feed_line(pred, noise=0.0)
    ahead = pred.estimate(t + 1.0)
    assert ahead.p_world[0] == pytest.approx(0.5 * (t + 1.0), abs=0.05)


def test_invalid_target_index_is_refused():
    with pytest.raises(ValueError, match="target_index"):
        PredictionConfig(target_index=3)


@pytest.mark.parametrize("r, q", [(0.0, 2.0), (-1.0, 2.0), (float("nan"), 2.0), (2.0, -0.1)])
def test_a_measurement_variance_not_above_0_or_a_negative_process_noise_is_refused(r, q):
    with pytest.raises(ValueError, match="r must be > 0"):
        PredictionConfig(r=r, q=q)


def _feed_circle(pred, v=0.7, w=0.07, seconds=30.0, rate=30.0, noise=0.05, seed=0):
    """The deck on a circle (speed v, turn rate w) measured with noise; returns the last time."""
    rng = np.random.default_rng(seed)
    radius, t = v / w, 0.0
    for _ in range(int(seconds * rate)):
        t += 1 / rate
        p = (radius * np.sin(w * t), radius * (1 - np.cos(w * t)))
        pred.update(t, (p[0] + noise * rng.standard_normal(), p[1] + noise * rng.standard_normal()))
    return t


def test_the_acceleration_model_predicts_a_turning_decks_velocity_ahead_better_than_constant_velocity():
    v, w, lead = 0.7, 0.07, 0.6
    errors = {}
    # q: the acceleration's variance for constant velocity, the jerk's for constant acceleration (a circle's jerk
    # is v w^2 = 0.003 m/s^3; over 5 seeds the acceleration's error is 0.10 m/s^2 at q = 0.01, 0.022 at 0.001).
    for model, q in (("constant_velocity", 0.5), ("constant_acceleration", 0.001)):
        pred = PlatformPredictor(PredictionConfig(q_model="white_noise", q=q, r=0.01, motion_model=model))
        t = _feed_circle(pred, v, w)
        truth = (v * np.cos(w * (t + lead)), v * np.sin(w * (t + lead)))
        est = pred.estimate(t)
        errors[model] = float(np.hypot(*(np.subtract(est.velocity_after(lead), truth))))
        if model == "constant_acceleration":
            centripetal = (-v * w * np.sin(w * t), v * w * np.cos(w * t))       # v^2 / r towards the centre
            assert np.hypot(*np.subtract(est.a_world, centripetal)) < 0.75 * v * w
    assert errors["constant_acceleration"] < errors["constant_velocity"]


def test_singers_acceleration_decays_so_an_unseen_deck_is_extrapolated_at_a_bounded_velocity():
    # A deck speeding up at 0.5 m/s^2 from rest, seen for 2 s, then not seen for 30 s.
    tau = 1.0
    models = {tau_s: PlatformPredictor(PredictionConfig(q_model="white_noise", q=1.0, r=0.01,
                                                        motion_model="constant_acceleration", acceleration_tau_s=tau_s))
              for tau_s in (math.inf, tau)}
    for pred in models.values():
        for k in range(121):
            t = k / 60
            pred.update(t, (0.25 * t * t, 0.0))
    t_seen = 2.0
    constant, singer = models[math.inf].estimate(t_seen + 30.0), models[tau].estimate(t_seen + 30.0)
    now = models[tau].estimate(t_seen)
    assert now.a_world[0] > 0.2 and now.v_world[0] == pytest.approx(1.0, abs=0.25)
    # Singer: the velocity gains a tau at most, and the position runs on linearly with it.
    assert singer.v_world[0] == pytest.approx(now.v_world[0] + now.a_world[0] * tau, rel=1e-3)
    assert singer.p_world[0] < now.p_world[0] + 30.0 * singer.v_world[0]
    assert constant.v_world[0] > now.v_world[0] + 25.0 * now.a_world[0]           # the constant one runs away
    # The feed-forward's velocity a lead ahead, from the same model.
    lead = 0.7
    expected = now.v_world[0] + now.a_world[0] * tau * (1.0 - math.exp(-lead / tau))
    assert now.velocity_after(lead)[0] == pytest.approx(expected, rel=1e-9)
    assert models[tau].estimate(t_seen + lead).v_world[0] == pytest.approx(expected, rel=1e-9)


def test_a_non_positive_acceleration_time_constant_is_refused():
    with pytest.raises(ValueError, match="acceleration_tau_s"):
        PredictionConfig(motion_model="constant_acceleration", q_model="white_noise", acceleration_tau_s=0.0)


def test_the_acceleration_model_needs_the_white_noise_process_model():
    with pytest.raises(ValueError, match="white_noise"):
        PredictionConfig(motion_model="constant_acceleration", q_model="constant")
    with pytest.raises(ValueError, match="motion_model"):
        PredictionConfig(motion_model="turning")


@pytest.mark.parametrize("order", [2, 3])
def test_the_process_noise_is_filterpys_discrete_white_noise_model(order):
    from filterpy.common import Q_discrete_white_noise

    from companion.core.prediction import white_noise_Q

    for dt in (1e-3, 1 / 60, 0.1, 0.37, 2.0):
        assert np.array_equal(white_noise_Q(order, dt, 0.5), Q_discrete_white_noise(dim=order, dt=dt, var=0.5))


def test_a_shift_of_the_world_frame_moves_the_estimate_and_later_measurements_agree():
    p = PlatformPredictor(DEFAULT)
    for k in range(20):
        p.update(k * 0.05, (1.0 + 0.5 * k * 0.05, 2.0))
    before = p.estimate(1.0)
    p.shift(0.0, 10.0)                                  # the EKF's frame stepped 10 m east
    after = p.estimate(1.0)
    assert after.p_world[1] - before.p_world[1] == pytest.approx(10.0) and after.v_world == before.v_world
    assert p.update(1.0, (1.0 + 0.5 * 1.0, 12.0))       # the next measurement, in the new frame: not gated out


@pytest.mark.parametrize("config", [
    PAPER, DEFAULT,
    PredictionConfig(q_model="white_noise", q=0.3, r=0.02, motion_model="constant_acceleration"),
    PredictionConfig(q_model="white_noise", q=0.3, r=0.02, motion_model="constant_acceleration", acceleration_tau_s=2.0),
], ids=["paper", "default", "constant_acceleration", "singer"])
def test_the_filter_is_filterpys_kalman_filter(config):
    # The filter's equations are written out (filterpy's general filter cost most of the core's filter time);
    # filterpy's own, fed the same matrices, must give the same estimate at every step.
    from filterpy.kalman import KalmanFilter

    from companion.core.prediction import _F

    pred = PlatformPredictor(config)
    rng = np.random.default_rng(4)
    t, ref = 0.0, None
    for _ in range(400):
        t += rng.uniform(0.01, 0.05)                   # irregular frames
        z = (0.5 * t + 0.05 * rng.standard_normal(), -0.2 * t + 0.05 * rng.standard_normal())
        pred.update(t, z)
        if ref is None:
            n = len(pred.kf.x)
            ref = KalmanFilter(dim_x=n, dim_z=2)
            ref.x, ref.P, ref.H, ref.R = pred.kf.x.copy(), pred.kf.P.copy(), np.eye(2, n), config.r * np.eye(2)
            t_ref = t
            continue
        ref.predict(F=_F(t - t_ref, pred._order, pred._tau_s), Q=pred._Q(t - t_ref))
        ref.update(np.array(z))
        t_ref = t
        np.testing.assert_allclose(pred.kf.x, ref.x, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(pred.kf.P, ref.P, rtol=1e-9, atol=1e-12)
