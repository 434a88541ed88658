"""Outputs do what they say: --gif is an animated GIF of the run; train.py library logs to
TensorBoard (scalars, figures, a real hp_metric); train.py --help lists its subcommands."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_write_gif_replays_the_run(tmp_path):
    from PIL import Image

    from tptorch.experiments.execute import write_gif
    from tptorch.experiments.scenes import stdout_to_stderr

    with stdout_to_stderr():
        from tptorch.sim import SimEnv

        env = SimEnv()
    try:
        robot, _ = env.reset()
        ref = np.repeat(robot[None], 50, 0)
        ref[:, 1] += np.linspace(0.0, 0.15, 50)  # 15 cm sideways in 1 s
        result = env.track(ref)
        path = write_gif(env, [result], tmp_path / "run.png", fps=10)
        assert path.suffix == ".gif"
        with Image.open(path) as im:
            assert im.is_animated and im.n_frames == 11 and im.size == (320, 240)
            im.seek(0)
            first = np.asarray(im.convert("RGB"), dtype=float)
            im.seek(im.n_frames - 1)
            last = np.asarray(im.convert("RGB"), dtype=float)
        assert np.abs(first - last).mean() > 0.5  # the arm moved between the first and the last frame
    finally:
        env.close()


def test_train_help_lists_the_subcommands(capsys):
    r = subprocess.run([sys.executable, "train.py", "--help"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "library" in r.stdout and "fit" in r.stdout
    # The refused Lightning subcommands in-process (the entry point is the one run above; each
    # extra interpreter costs seconds of imports).
    import importlib.util

    spec = importlib.util.spec_from_file_location("train_script", ROOT / "train.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    capsys.readouterr()
    for gone in ("validate", "test", "predict"):
        rc = mod.main([gone])
        err = capsys.readouterr().err
        assert rc == 2 and "train.py" in err and "fit" in err and repr(gone) in err, (gone, err)


@pytest.mark.parametrize("engine", ["plain", "lightning"])
def test_library_logs_scalars_figure_and_a_real_hp_metric(tmp_path, engine):
    import json

    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from tptorch.training import train_library

    train_library([ROOT / "configs" / "skills" / "drop.yaml"], demos_dir=str(ROOT / "assets" / "demos"),
                  out_dir=tmp_path / "skills", figures_dir=tmp_path / "figures", log_dir=tmp_path / "logs",
                  progress=False, engine=engine)
    (run,) = (tmp_path / "logs" / "drop").glob("version_*")
    ea = EventAccumulator(str(run), size_guidance={"images": 0, "scalars": 0})
    ea.Reload()
    tags = ea.Tags()
    assert "figure" in tags["images"]
    for tag in ("loglik", "chosen_k", "train_s", "duration_s/0"):
        assert tag in tags["scalars"], tag
    report = json.loads((tmp_path / "skills" / "drop.json").read_text())
    curve = [s.value for s in ea.Scalars("loglik")]
    if engine == "plain":  # (the Lightning module logs the best-BIC candidate's curve while EM runs)
        assert curve == pytest.approx(report["loglik_curve"], rel=1e-6)  # float32 in the event file
    hp = ea.Scalars("hp_metric")[-1].value
    assert hp == pytest.approx(report["loglik_curve"][-1], rel=1e-6) and hp != -1
    assert ea.Scalars("chosen_k")[-1].value == report["chosen_k"]
