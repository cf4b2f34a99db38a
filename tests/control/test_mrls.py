from __future__ import annotations

import numpy as np
import pytest
from conftest import prbs, random_stable_arx

from apc_gateway.control import AdaptationSettings, ArxModel, Mrls, ParameterError


def _identify(model: ArxModel, u: np.ndarray, est: Mrls, switch=None):
    """Drive `model` with u, feed MRLS, return the parameter-error history."""
    n, m, r = model.n, model.m, model.r
    yh = np.zeros((n, r))
    uh = np.zeros((m, model.s))
    errors = []
    for k in range(u.shape[0]):
        if switch is not None and k == switch[0]:
            model = switch[1]
        psi = model.regressor(yh, uh)
        y = model.parameter_matrix() @ psi
        est.update(psi, y)
        errors.append(np.max(np.abs(est.theta - model.to_theta())))
        yh = np.vstack([y, yh[:-1]])
        uh = np.vstack([u[k], uh[:-1]])
    return np.array(errors)


@pytest.mark.parametrize(("r", "s"), [(2, 2), (3, 2)])
def test_mrls_recovers_the_true_parameters_under_prbs(rng, r, s):
    model = random_stable_arx(rng, r, s, 2, 2)
    est = Mrls(np.zeros((model.n_regressors, r)), AdaptationSettings(forgetting=1.0, p0=1e6))
    errors = _identify(model, prbs(rng, 400, s), est)
    assert errors[-1] < 1e-3
    assert est.P.shape == (model.n_regressors,) * 2
    np.testing.assert_allclose(est.P, est.P.T, rtol=0, atol=0)


def test_forgetting_tracks_a_parameter_jump(rng):
    before = random_stable_arx(rng, 2, 2, 2, 2)
    after = ArxModel(before.A * 0.7, before.B * 1.5)
    est = Mrls(np.zeros((before.n_regressors, 2)), AdaptationSettings(forgetting=0.98, p0=1e4))
    errors = _identify(before, prbs(rng, 1500, 2), est, switch=(700, after))
    assert errors[699] < 1e-3
    assert errors[700] > 0.1
    assert errors[-1] < 1e-3


def _samples_to_converge(errors: np.ndarray, start: int, tol: float = 1e-3) -> int:
    bad = np.flatnonzero(errors[start:] > tol)
    return int(bad[-1] + 1) if bad.size else 0


def test_covariance_reset_fires_on_a_jump_and_speeds_up_reconvergence(rng):
    before = random_stable_arx(rng, 2, 2, 2, 2)
    after = ArxModel(before.A * 0.6, before.B * 1.8)
    u = prbs(rng, 3000, 2)
    runs = {}
    for name, threshold in (("without", None), ("with", 0.05)):
        est = Mrls(
            np.zeros((before.n_regressors, 2)),
            AdaptationSettings(forgetting=1.0, p0=1e4, reset_threshold=threshold),
        )
        errors = _identify(before, u, est, switch=(1000, after))
        runs[name] = (est, errors)
    est_with, err_with = runs["with"]
    _, err_without = runs["without"]
    events = est_with.drain_events()
    jump_resets = [e for e in events if e.kind == "covariance_reset" and e.sample > 1000]
    assert jump_resets and jump_resets[0].cause == "prediction_error"
    assert jump_resets[0].sample == 1001  # the first sample after the change
    n_with = _samples_to_converge(err_with, 1000)
    n_without = _samples_to_converge(err_without, 1000)
    assert n_with < 100
    assert n_with < n_without / 5, (n_with, n_without)


def test_trace_stays_bounded_with_forgetting_and_no_excitation():
    est = Mrls(np.zeros((8, 2)), AdaptationSettings(forgetting=0.98, p0=100.0, trace_max=1e4))
    psi = np.zeros(8)
    y = np.zeros(2)
    traces = np.empty(100_000)
    for k in range(100_000):
        est.update(psi, y)
        traces[k] = est.trace
    assert traces.max() <= 1e4 * (1 + 1e-12)
    assert np.isfinite(est.P).all()
    assert est.trace_bound_count == 1  # engaged once and stayed engaged (an edge, not spam)
    events = est.drain_events()
    assert [e.kind for e in events] == ["trace_bound"]
    # without the bound the trace would have grown as 0.98^-k: 800 * 1.02^100000 = inf


def test_dead_zone_and_freeze_stop_updates():
    est = Mrls(np.zeros((2, 1)), AdaptationSettings(dead_zone=0.1))
    est.update(np.array([1.0, 0.0]), np.array([0.05]))
    assert not est.updated
    np.testing.assert_array_equal(est.theta, 0.0)
    est.update(np.array([1.0, 0.0]), np.array([0.5]))
    assert est.updated
    est.frozen = True
    theta = est.theta.copy()
    e = est.update(np.array([1.0, 0.0]), np.array([5.0]))
    assert not est.updated
    np.testing.assert_array_equal(est.theta, theta)
    assert e[0] == pytest.approx(5.0 - theta[0, 0])


def test_requested_reset_is_an_event():
    est = Mrls(np.zeros((3, 1)), AdaptationSettings(p0=7.0))
    est.update(np.ones(3), np.ones(1))
    est.reset_covariance()
    np.testing.assert_array_equal(est.P, 7.0 * np.eye(3))
    assert est.resets == 1
    assert est.drain_events()[-1].cause == "request"


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"forgetting": 0.0}, r"forgetting must be in \(0, 1\], got 0.0"),
        ({"forgetting": 1.2}, r"forgetting must be in \(0, 1\], got 1.2"),
        ({"p0": -1.0}, "p0 must be > 0, got -1.0"),
        ({"trace_max": 0.0}, "trace_max must be > 0, got 0.0"),
    ],
)
def test_bad_settings_are_refused(kwargs, message):
    with pytest.raises(ParameterError, match=message):
        AdaptationSettings(**kwargs)


def test_state_round_trip():
    est = Mrls(np.zeros((4, 2)), AdaptationSettings(forgetting=0.99))
    rng = np.random.default_rng(1)
    for _ in range(50):
        est.update(rng.normal(size=4), rng.normal(size=2))
    other = Mrls(np.zeros((4, 2)), AdaptationSettings(forgetting=0.99))
    other.restore(est.state())
    np.testing.assert_allclose(other.P, est.P, rtol=1e-14)
    np.testing.assert_array_equal(other.theta, est.theta)
    psi, y = rng.normal(size=4), rng.normal(size=2)
    np.testing.assert_allclose(other.update(psi, y), est.update(psi, y), rtol=1e-12)


def test_state_is_a_copy_even_for_one_output():
    est = Mrls(np.zeros((3, 1)), AdaptationSettings())
    saved = est.state()
    est.update(np.ones(3), np.ones(1))
    assert not np.shares_memory(saved["theta"], est.theta)
    np.testing.assert_array_equal(saved["theta"], 0.0)


def test_restore_keeps_the_reset_hold_off():
    settings = AdaptationSettings(p0=10.0, reset_threshold=0.5, reset_holdoff=20)
    est = Mrls(np.zeros((2, 1)), settings)
    psi = np.array([1.0, 0.0])
    est.update(psi, np.array([5.0]))  # reset at sample 1
    assert est.resets == 1
    other = Mrls(np.zeros((2, 1)), settings)
    for _ in range(50):  # an estimator that already ran
        other.update(np.array([0.0, 1.0]), np.zeros(1))
    other.restore(est.state())
    for target in (est, other):
        target.update(psi, np.array([50.0]))  # inside the hold-off: no second reset
    assert est.resets == other.resets == 1


def test_the_sample_that_triggers_a_reset_is_not_fitted():
    """An outlier resets P but does not drag the estimate to itself."""
    est = Mrls(np.array([[0.9], [0.5]]), AdaptationSettings(p0=1000.0, reset_threshold=0.5))
    psi = np.array([1.0, 1.0])
    est.update(psi, np.array([1.4 + 10.0]))  # a spike of +10
    assert est.resets == 1
    np.testing.assert_array_equal(est.theta, [[0.9], [0.5]])


def test_samples_whose_regressor_holds_the_outlier_are_not_fitted_either():
    settings = AdaptationSettings(p0=1000.0, reset_threshold=0.5, reset_skip=2)
    est = Mrls(np.array([[0.9], [0.5]]), settings)
    psi = np.array([1.0, 1.0])
    est.update(psi, np.array([1.4 + 10.0]))  # the outlier: reset, not fitted
    for _ in range(2):  # the next two (their regressor would carry it): not fitted
        est.update(np.array([11.4, 1.0]), np.array([3.0]))
        assert not est.updated
    np.testing.assert_array_equal(est.theta, [[0.9], [0.5]])
    est.update(psi, np.array([1.6]))  # then adaptation goes on, with the reset covariance
    assert est.updated and est.resets == 1 and est.theta[0, 0] != 0.9


def test_the_skip_window_survives_a_restore_and_requested_resets_do_not_skip():
    settings = AdaptationSettings(p0=1000.0, reset_threshold=0.5, reset_skip=3)
    est = Mrls(np.zeros((2, 1)), settings)
    psi = np.array([1.0, 0.0])
    est.update(psi, np.array([5.0]))  # error-triggered reset: 3 samples not fitted
    est.update(psi, np.array([0.1]))
    assert est.state()["skip_left"] == 2
    other = Mrls(np.zeros((2, 1)), settings)
    other.restore(est.state())
    for target in (est, other):
        target.update(psi, np.array([0.1]))
        target.update(psi, np.array([0.1]))
        assert not target.updated
        target.update(psi, np.array([0.1]))
        assert target.updated
    fresh = Mrls(np.zeros((2, 1)), settings)
    fresh.reset_covariance()  # an operator's request: nothing to skip
    fresh.update(psi, np.array([0.1]))
    assert fresh.updated


def test_reset_skip_must_be_a_non_negative_integer():
    with pytest.raises(ParameterError, match="reset_skip must be >= 0"):
        AdaptationSettings(reset_skip=-1)
    with pytest.raises(ParameterError, match="reset_skip must be an integer"):
        AdaptationSettings(reset_skip=1.5)  # type: ignore[arg-type]


def test_loss_of_definiteness_resets_instead_of_diverging():
    est = Mrls(np.zeros((2, 1)), AdaptationSettings(p0=1.0))
    est._Q[:] = np.array([[1.0, 0.0], [0.0, -1.0]])  # rounding made P indefinite
    est.update(np.array([0.0, 1.0]), np.ones(1))
    assert est.drain_events()[-1].cause == "numerical"
    np.testing.assert_array_equal(est.P, np.eye(2))
