"""Calibrated success probability: isotonic fit (against scikit-learn), shrinkage, storage, Brier."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tptorch.calibration import (
    CALIBRATION_FILE, SuccessCalibration, brier_score, evaluate, interpolation_axis, load_calibration,
    pool_adjacent_violators, reliability_table, save,
)

sklearn_isotonic = pytest.importorskip("sklearn.isotonic")


def test_pool_adjacent_violators_matches_scikit_learn():
    rng = np.random.default_rng(0)
    for _ in range(20):
        n = int(rng.integers(2, 60))
        y = rng.normal(size=n) + np.linspace(0, 2, n)
        w = rng.uniform(0.1, 3.0, size=n)
        fitted, starts, weights = pool_adjacent_violators(y, w)
        ref = sklearn_isotonic.isotonic_regression(y, sample_weight=w)
        np.testing.assert_allclose(fitted, ref, atol=1e-12)
        assert np.all(np.diff(fitted) >= -1e-12)
        assert weights.sum() == pytest.approx(w.sum())


def test_fit_without_pseudocount_is_scikit_learns_isotonic_regression():
    rng = np.random.default_rng(1)
    c = np.round(rng.normal(0, 20, size=300), 0)  # rounded: many ties
    s = rng.random(300) < 1 / (1 + np.exp(-c / 8))
    cal = SuccessCalibration.fit(c, s, pseudocount=0.0)
    # same fit; interpolation on the asinh axis (isotonic regression is invariant to monotone maps)
    ref = sklearn_isotonic.IsotonicRegression(out_of_bounds="clip").fit(interpolation_axis(c), s.astype(float))
    grid = np.linspace(-80, 80, 1001)
    np.testing.assert_allclose(cal.predict(grid), ref.predict(interpolation_axis(grid)), atol=1e-12)
    assert np.all(np.diff(cal.predict(grid)) >= 0)


def test_pseudocount_shrinks_blocks_towards_the_base_rate():
    cal = SuccessCalibration.fit([0.0, 1.0, 2.0, 3.0], [False, False, True, True], pseudocount=1.0)
    # blocks {0, 1} → 0 and {2, 3} → 1, two episodes each; base rate 1/2: (0 + 1/2)/3 and (2 + 1/2)/3
    np.testing.assert_allclose(cal.predict([-5.0, 0.5, 2.5, 9.0]), [1 / 6, 1 / 6, 5 / 6, 5 / 6])
    # between the blocks: linear in asinh(c / 10) from 1/6 at c = 1 to 5/6 at c = 2
    t = (np.arcsinh(0.15) - np.arcsinh(0.1)) / (np.arcsinh(0.2) - np.arcsinh(0.1))
    assert float(cal.predict(1.5)) == pytest.approx(1 / 6 + t * 4 / 6)
    assert float(cal.predict(np.nan)) == pytest.approx(0.5)
    assert float(cal.predict(-np.inf)) == pytest.approx(1 / 6)
    # a small block shrunk below a large one is pooled back into order
    c = np.r_[np.zeros(50), [1.0]]
    s = np.r_[np.ones(25), np.zeros(25), [0.6 > 0.5]].astype(bool)  # 50 at rate 0.5, one success above
    cal = SuccessCalibration.fit(c, s, pseudocount=20.0)
    assert np.all(np.diff(cal.probability) >= 0)


def test_calibration_beats_base_rate_on_fresh_episodes():
    """Episodes whose success probability is a logistic function of the confidence: the map fitted
    on one draw has a lower Brier score than the base-rate predictor on another draw."""
    rng = np.random.default_rng(2)

    def draw(n):
        c = np.concatenate([rng.uniform(-3000, -20, n // 4), rng.normal(10, 15, n - n // 4)])
        return c, rng.random(n) < 1 / (1 + np.exp(-np.clip((c - 5) / 4, -50, 50)))

    cal = SuccessCalibration.fit(*draw(200))
    c, s = draw(200)
    ev = evaluate(cal, c, s)
    assert ev["brier"] < ev["brier_base_rate"] - 0.05
    assert ev["brier"] < ev["brier_own_rate"]
    assert sum(r["episodes"] for r in ev["reliability"]) == 200
    # a constant predictor's Brier score is p(1 − p) + (p − rate)² in closed form
    rate = s.mean()
    assert ev["brier_base_rate"] == pytest.approx(rate * (1 - rate) + (cal.base_rate - rate) ** 2)


def test_save_load_roundtrip_and_bad_files(tmp_path):
    cal = SuccessCalibration.fit([-100.0, -3.0, 4.0, 20.0, 30.0], [False, False, True, False, True],
                                 source={"sweep": "test"})
    assert load_calibration(tmp_path) is None
    path = save(cal, tmp_path)
    assert path.name == CALIBRATION_FILE
    back = load_calibration(tmp_path)
    np.testing.assert_allclose(back.predict([-200, 0, 10, 25, 99]), cal.predict([-200, 0, 10, 25, 99]))
    assert back.source == {"sweep": "test"} and back.episodes == 5
    (tmp_path / CALIBRATION_FILE).write_text("{not json")
    with pytest.raises(ValueError, match="calibration.json: not valid JSON"):
        load_calibration(tmp_path)
    d = cal.to_dict()
    d["probability"] = list(reversed(d["probability"]))
    (tmp_path / CALIBRATION_FILE).write_text(json.dumps(d))
    with pytest.raises(ValueError, match="non-decreasing"):
        load_calibration(tmp_path)


def test_fit_and_score_input_errors():
    with pytest.raises(ValueError, match="equal lengths"):
        SuccessCalibration.fit([1.0, 2.0], [True])
    with pytest.raises(ValueError, match="non-finite"):
        SuccessCalibration.fit([1.0, -np.inf], [True, False])
    with pytest.raises(ValueError, match="at least 2"):
        SuccessCalibration.fit([1.0], [True])
    assert brier_score([0.2, 0.9], [0, 1]) == pytest.approx((0.04 + 0.01) / 2)
    table = reliability_table([0.05, 0.07, 0.95], [0, 1, 1], bins=10)
    assert [t["episodes"] for t in table] == [2, 1] and table[0]["observed"] == pytest.approx(0.5)


def test_cli_fit_and_evaluate_on_sweep_files(tmp_path, capsys):
    from tptorch.calibration import main

    rng = np.random.default_rng(5)

    def sweep(path, n):
        c = rng.normal(0, 30, n)
        s = rng.random(n) < 1 / (1 + np.exp(-np.clip(c / 5, -50, 50)))
        eps = [{"candidate": i % 2, "confidence": float(x), "success": bool(y)} for i, (x, y) in enumerate(zip(c, s))]
        eps.append({"candidate": 2, "confidence": 1e3, "success": False})  # the plain-optimum comparison: left out
        path.write_text(json.dumps({"episodes": eps}))

    sweep(tmp_path / "fit.json", 120)
    sweep(tmp_path / "test.json", 120)
    assert main(["fit", "--sweep", str(tmp_path / "fit.json"), "--calibration", str(tmp_path)]) == 0
    fit = json.loads(capsys.readouterr().out)
    assert load_calibration(tmp_path).episodes == 120 and fit["episodes"] == 120
    assert main(["evaluate", "--sweep", str(tmp_path / "test.json"), "--calibration", str(tmp_path),
                 "--figure", str(tmp_path / "rel.png")]) == 0
    ev = json.loads(capsys.readouterr().out)
    assert ev["brier"] < ev["brier_base_rate"] and (tmp_path / "rel.png").exists()
    assert main(["evaluate", "--sweep", str(tmp_path / "missing.json"), "--calibration", str(tmp_path)]) == 2
    assert "--sweep" in capsys.readouterr().err
