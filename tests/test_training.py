"""Tests of the Lightning training wrapper (tptorch.training), train.py and tptorch.figures.

Synthetic demonstrations: scripted straight-line grasps (start → above the target → down → close
the gripper → lift), short enough that a whole EM run takes well under a second.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch
import yaml

import lightning.pytorch as L  # noqa: E402

from tptorch import data as tdata  # noqa: E402
from tptorch.data import Demonstration  # noqa: E402
from tptorch.manifolds.quaternion import quat_multiply, rotvec_to_quat  # noqa: E402
from tptorch.skill import Skill, SkillSpec  # noqa: E402
from tptorch.training import (  # noqa: E402
    SkillDataModule,
    SkillEMModule,
    quiet_lightning,
    read_skill_config,
)

ROOT = Path(__file__).resolve().parents[1]
DOWN = torch.tensor([0.0, 1.0, 0.0, 0.0])
SPEC = SkillSpec("grasp_top", ("o",), (), ("o", "r"))


@pytest.fixture(autouse=True, scope="module")
def _fast_em():
    # As train.py does: one thread (small tensors; OpenMP stalls on a loaded machine) and no
    # subnormal floats (clamped responsibilities make them; they are very slow on x86).
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)
    yield
    torch.set_flush_denormal(False)
    torch.set_num_threads(threads)


def _segment(a, b, n):
    s = torch.linspace(0, 1, n)[:, None]
    return a + (0.5 - 0.5 * torch.cos(math.pi * s)) * (b - a)


def make_demos(skill, M, seed, *, target="o", free=(), noise=1e-3):
    """Grasp-like demonstrations of ``skill`` towards object (or free parameter) ``target``.

    Objects ``o`` and ``b`` are recorded; with ``free=("d",)`` the target pose is the free
    parameter ``d``. The geometry is fixed in the target's frame, with varied start and timing."""
    g = torch.Generator().manual_seed(seed)
    u = lambda *s: torch.rand(*s, generator=g)  # noqa: E731
    demos = []
    for _ in range(M):
        t_pos = torch.tensor([0.35, -0.15, 0.01]) + torch.tensor([0.2, 0.3, 0.0]) * u(3)
        t_q = rotvec_to_quat(torch.tensor([0.0, 0.0, float(u(1)) - 0.5]))
        start = torch.tensor([0.3, -0.1, 0.3]) + torch.tensor([0.2, 0.2, 0.1]) * u(3)
        q = quat_multiply(t_q, DOWN)
        n1, n2, n3, n4 = 22 + int(6 * u(1)), 14 + int(4 * u(1)), 8, 14 + int(4 * u(1))
        above, lift = t_pos + torch.tensor([0, 0, 0.1]), t_pos + torch.tensor([0, 0, 0.12])
        pos = torch.cat([_segment(start, above, n1), _segment(above, t_pos, n2), t_pos.expand(n3, 3),
                         _segment(t_pos, lift, n4)])
        pos = pos + noise * torch.randn(pos.shape, generator=g)
        T = pos.shape[0]
        grip = torch.cat([torch.full((n1 + n2, 1), 0.08), _segment(torch.tensor([0.08]), torch.tensor([0.03]), n3),
                          torch.full((n4, 1), 0.03)])
        # Small orientation and gripper jitter: no component has an exactly singular covariance.
        q = quat_multiply(q.expand(T, 4), rotvec_to_quat(0.01 * torch.randn(T, 3, generator=g)))
        grip = grip + 1e-4 * torch.randn(grip.shape, generator=g)
        robot = torch.cat([pos, q, grip], -1)
        pose = torch.cat([t_pos, t_q])
        o = (pose if not free else torch.cat([pos[0] - torch.tensor([0, 0, 0.1]), t_q])).expand(T, 7).clone()
        b = torch.cat([torch.tensor([0.5, 0.3, 0.0]) + 0.05 * u(3), torch.tensor([1.0, 0, 0, 0])]).expand(T, 7).clone()
        fp = {"d": pose} if free else {}
        demos.append(Demonstration(skill, robot, {"o": o, "b": b}, 50.0, fp))
    return demos


def _trainer(max_epochs, tmp_path, **kw):
    quiet_lightning()
    from lightning.pytorch.loggers import TensorBoardLogger

    return L.Trainer(max_epochs=max_epochs, logger=TensorBoardLogger(str(tmp_path / "logs"), name="t"),
                     enable_checkpointing=False, enable_model_summary=False, enable_progress_bar=False,
                     log_every_n_steps=1, num_sanity_val_steps=0, accelerator="cpu", devices=1, **kw)


@pytest.fixture(scope="module")
def demo_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("demos") / "grasp_top.npz"
    tdata.save(path, make_demos("grasp_top", 6, seed=0))
    return path


def _skill_config(tmp_path, name, demos, objects, free=(), frames=("o", "r"), **extra_data):
    cfg = {"seed_everything": 0,
           "data": {"skill": name, "demos": str(demos), "objects": list(objects), "free_parameters": list(free),
                    "frames": list(frames) if not isinstance(frames, str) else frames, "subsample": 4, **extra_data},
           "model": {"candidates": [2, 3, 4], "tol": 1e-6},
           "trainer": {"max_epochs": 60}}
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def _run(*args, timeout=120):
    return subprocess.run([sys.executable, str(ROOT / "train.py"), *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


# ---------------------------------------------------------------------------------------------
# the Lightning loop
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def lightning_run(demo_file, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("run")
    dm = SkillDataModule("grasp_top", str(demo_file), ["o"], [], ["o", "r"], subsample=4)
    module = SkillEMModule(out=str(tmp / "grasp_top.skill"), figure=str(tmp / "skill_grasp_top.png"),
                           candidates=[2, 3, 4], tol=1e-6)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        _trainer(60, tmp).fit(module, datamodule=dm)
    return module, dm, tmp


def test_lightning_loglik_never_decreases(demo_file, tmp_path):
    # Without the covariance ridge every M-step maximises the expected log-likelihood, so EM
    # cannot lower the likelihood. (With the default ridge the M-step is a regularised one and
    # fit() itself may dip by ~1e-3 nats per sample; the ridge is the model's, not the loop's.)
    dm = SkillDataModule("grasp_top", str(demo_file), ["o"], [], ["o", "r"], subsample=4)
    tiny = {"position": 1e-12, "orientation": 1e-12, "gripper": 1e-12}
    module = SkillEMModule(candidates=[2, 3, 4], tol=1e-7, ridge=tiny)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        _trainer(40, tmp_path).fit(module, datamodule=dm)
    hist = torch.stack(module._history)  # (iters, C, R)
    assert hist.shape[0] >= 3
    assert bool((hist[1:] - hist[:-1] >= -1e-9).all()), "EM decreased the log-likelihood"


def test_lightning_matches_fit(lightning_run, demo_file):
    module, dm, _ = lightning_run
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref, report = Skill.fit(SPEC, tdata.load(demo_file), candidates=(2, 3, 4), subsample=4, max_iter=60, tol=1e-6)
    got = module.skill
    assert got.n_components == ref.n_components == report["chosen_k"]
    assert module.report["bic"] == pytest.approx(report["bic"], rel=1e-12)
    torch.testing.assert_close(torch.stack(module._history), report["loglik_history"], atol=1e-10, rtol=0)
    a, b = ref.state_dict(), got.state_dict()
    assert a.keys() == b.keys()
    for k in a:
        if a[k].dtype.is_floating_point:
            same_inf = torch.isinf(a[k]) == torch.isinf(b[k])
            assert bool(same_inf.all()), k
            fin = torch.isfinite(a[k])
            torch.testing.assert_close(b[k][fin], a[k][fin], atol=1e-8, rtol=0, msg=k)
        else:
            assert torch.equal(a[k], b[k]), k


def test_lightning_stops_on_convergence_and_writes_files(lightning_run):
    module, _, tmp = lightning_run
    assert module.converged
    assert len(module._history) - 1 < 60
    assert module.loglik_delta < 1e-6
    skill = Skill.load(tmp / "grasp_top.skill", expected_name="grasp_top")
    assert skill.n_components == module.skill.n_components
    summary = json.loads((tmp / "grasp_top.json").read_text())
    assert summary["chosen_k"] == skill.n_components and summary["frames"] == ["o", "r"]
    assert len(summary["duration_mean_s"]) == skill.n_components
    png = (tmp / "skill_grasp_top.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    events = list((tmp / "logs" / "t").rglob("events.out.tfevents*"))
    assert events, "no TensorBoard event file"
    assert not list(tmp.glob("*.tmp"))


# ---------------------------------------------------------------------------------------------
# configs
# ---------------------------------------------------------------------------------------------

PAPER_TABLE = {  # the paper's §6 table: O_a, F_a, TP_a (see docs/design.md)
    "grasp_top": (["o"], [], ["o", "r"]),
    # deliberate deviation (see configs/skills/grasp_side.yaml): the platform as object and frame
    "grasp_side": (["o", "platform"], [], ["o", "r", "platform"]),
    "translate": (["o"], ["d"], ["d", "r"]),
    "insert": (["o", "b1"], [], ["b1", "r"]),
    "drop": (["o", "b2"], [], ["b2", "r"]),
}


def test_shipped_skill_configs_follow_design():
    lib = yaml.safe_load((ROOT / "configs" / "library.yaml").read_text())
    assert [Path(p).stem for p in lib["skills"]] == list(PAPER_TABLE)
    for name, (objects, free, frames) in PAPER_TABLE.items():
        cfg = read_skill_config(ROOT / "configs" / "skills" / f"{name}.yaml")
        d = cfg["data"]
        assert (d["skill"], d["objects"], d["free_parameters"], d["frames"]) == (name, objects, free, frames)


def test_read_skill_config_unknown_key_raises(tmp_path, demo_file):
    path = _skill_config(tmp_path, "grasp_top", demo_file, ["o"])
    cfg = yaml.safe_load(path.read_text())
    cfg["model"]["candidatez"] = [3]
    path.write_text(yaml.safe_dump(cfg))
    with pytest.raises(ValueError, match="model.candidatez: unknown key"):
        read_skill_config(path)


def test_data_module_raises(demo_file):
    with pytest.raises(ValueError, match=r"data\.frames: .*unknown frame\(s\) \['x'\]"):
        SkillDataModule("grasp_top", str(demo_file), ["o"], [], ["o", "x"])
    with pytest.raises(FileNotFoundError, match="data.demos: .*does not exist"):
        SkillDataModule("grasp_top", "/nonexistent/demos.npz", ["o"], [], ["o", "r"])
    with pytest.raises(ValueError, match="holds demonstrations of 'grasp_top', not of 'drop'"):
        SkillDataModule("drop", str(demo_file), ["o"], [], ["o", "r"])


# ---------------------------------------------------------------------------------------------
# train.py
# ---------------------------------------------------------------------------------------------


@pytest.mark.slow  # runs a command in a fresh interpreter
def test_cli_library_writes_skills_and_table(tmp_path):
    demos = tmp_path / "demos"
    tdata.save(demos / "grasp_top.npz", make_demos("grasp_top", 5, seed=1))
    tdata.save(demos / "translate.npz", make_demos("translate", 6, seed=2, free=("d",)))
    c1 = _skill_config(tmp_path, "grasp_top", "unused.npz", ["o"])
    c2 = _skill_config(tmp_path, "translate", "unused.npz", ["o"], ["d"], frames=["d", "r"])
    out, fig = tmp_path / "skills", tmp_path / "figures"
    r = _run("library", "--skills", c1, c2, "--demos", demos, "--out", out, "--figures", fig, "--seed", 3,
             "--no-progress")
    assert r.returncode == 0, r.stderr[-2000:]
    assert "| grasp_top | 5 |" in r.stdout and "| translate | 6 |" in r.stdout
    for name, frames in (("grasp_top", ("o", "r")), ("translate", ("d", "r"))):
        skill = Skill.load(out / f"{name}.skill", expected_name=name)
        assert skill.spec.frames == frames
        assert (fig / f"skill_{name}.png").stat().st_size > 10_000
    table = json.loads((out / "table_fig2.json").read_text())
    assert [row["skill"] for row in table["rows"]] == ["grasp_top", "translate"]
    assert table["meta"]["seed"] == 3
    md = (out / "table_fig2.md").read_text()
    assert md.startswith("| skill | M_a | K_a | TP_a |") and "{d, r}" in md
    assert not list(out.glob("*.tmp"))


@pytest.mark.slow  # runs a command in a fresh interpreter
def test_cli_unknown_frame_exits_nonzero(tmp_path, demo_file):
    cfg = _skill_config(tmp_path, "grasp_top", demo_file, ["o"], frames=["o", "x"])
    r = _run("library", "--skills", cfg, "--out", tmp_path / "out", "--no-figures", "--no-progress")
    assert r.returncode == 2
    assert "data.frames" in r.stderr and "['x']" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "out").exists()


@pytest.mark.slow  # runs a command in a fresh interpreter
def test_cli_fit_missing_demo_file_exits_nonzero(tmp_path):
    cfg = _skill_config(tmp_path, "grasp_top", tmp_path / "missing.npz", ["o"])
    r = _run("fit", "--config", cfg)
    assert r.returncode == 2
    assert "data.demos" in r.stderr and "missing.npz" in r.stderr and "does not exist" in r.stderr
    assert "Traceback" not in r.stderr


def _train_main():
    import importlib.util

    spec = importlib.util.spec_from_file_location("train_script", ROOT / "train.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.main


def test_main_library_missing_demos_returns_2(tmp_path, demo_file, capsys):
    # In-process (the subprocess tests above cover the real entry point; this one is cheap).
    cfg = _skill_config(tmp_path, "grasp_top", demo_file, ["o"])
    rc = _train_main()(["library", "--skills", str(cfg), "--demos", str(tmp_path / "nowhere"),
                        "--out", str(tmp_path / "out"), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2
    assert "data.demos" in err and "nowhere" in err and "does not exist" in err
    assert not (tmp_path / "out").exists()


def test_main_library_unknown_config_key_returns_2(tmp_path, demo_file, capsys):
    cfg = _skill_config(tmp_path, "grasp_top", demo_file, ["o"])
    text = yaml.safe_load(cfg.read_text())
    text["data"]["frame"] = ["o", "r"]
    cfg.write_text(yaml.safe_dump(text))
    rc = _train_main()(["library", "--skills", str(cfg), "--out", str(tmp_path / "out"), "--no-progress"])
    assert rc == 2
    assert "data.frame: unknown key" in capsys.readouterr().err


def test_frames_auto_records_the_comparison(tmp_path, demo_file):
    from tptorch.figures import fig2_table
    from tptorch.training import train_skill

    cfg = read_skill_config(_skill_config(tmp_path, "grasp_top", demo_file, ["o"], frames="auto", frame_folds=2,
                                          frame_n_components=3))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        row = train_skill(cfg, out_dir=tmp_path / "out", figures_dir=None)
    scores = row["frames_auto"]["scores"]
    assert set(scores) == {"o", "r", "o+r"}
    assert row["TP_a"] == max(scores, key=scores.get).split("+")
    assert Skill.load(tmp_path / "out" / "grasp_top.skill").spec.frames == tuple(row["TP_a"])
    summary = json.loads((tmp_path / "out" / "grasp_top.json").read_text())
    assert summary["frame_choice"]["scores"] == pytest.approx(scores)
    assert "chosen automatically" in fig2_table([row])
