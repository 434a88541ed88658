from pathlib import Path

import pytest
import torch

torch.set_default_dtype(torch.float64)
# Small batched ops: one intra-op thread is faster than two on a loaded 2-core machine.
torch.set_num_threads(1)


# Seconds of the longest test files: the sum of each file's tests among the 40 slowest of one run of
# the whole suite (`bash scripts/test.sh --durations=40`, warm caches, compiled simulation controller).
# scripts/test.sh runs pytest-xdist with --no-loadscope-reorder, which hands out whole files in
# collection order (its default orders files by their number of tests, which put the few-test,
# minute-long files such as test_reproduce.py and test_backends.py last, while the other worker
# idled); this hook collects the longest files first. Stale numbers only change the order.
_FILE_SECONDS = {
    "test_cli_commands.py": 227, "test_benchmarks.py": 66, "test_backends.py": 56, "test_reliability.py": 52,
    "test_plan_scene_cli.py": 38, "test_training.py": 29, "test_examples.py": 27, "test_reproduce.py": 26,
    "test_sim_physics.py": 25, "test_plan_jsonl.py": 19, "test_planning.py": 16, "test_sim.py": 13,
    "test_execute.py": 10, "test_safety.py": 7,
}


def pytest_collection_modifyitems(config, items):
    items.sort(key=lambda item: -_FILE_SECONDS.get(Path(str(item.fspath)).name, 0))  # stable: files stay whole


@pytest.fixture
def gen():
    return torch.Generator().manual_seed(1234)


def random_quaternions(n, generator, dtype=torch.float64):
    q = torch.randn(n, 4, generator=generator, dtype=dtype)
    return q / q.norm(dim=-1, keepdim=True)


def random_spd(n, d, generator, scale=1.0):
    A = torch.randn(n, d, d, generator=generator)
    return scale * (A @ A.transpose(-1, -2) / d + 0.1 * torch.eye(d))


@pytest.fixture(params=["compiled", "torch"])
def both_paths(request, monkeypatch):
    """Run a test with the compiled kernels (tptorch._kernels) and again on the torch path."""
    from tptorch.settings import NUMERICS

    monkeypatch.setattr(NUMERICS, "compiled_kernels", request.param == "compiled")
    return request.param


SKILL_NAMES = ("grasp_top", "grasp_side", "translate", "insert", "drop")


def train_shipped_skill(name: str):
    """One skill from the shipped demonstrations with its config's settings, as train.py does."""
    from pathlib import Path

    from tptorch import data
    from tptorch.manifolds import ROBOT
    from tptorch.models.conditions import ConditionRegularization
    from tptorch.models.tp_gmm import Regularization
    from tptorch.skill import Skill, SkillSpec
    from tptorch.training import read_skill_config

    root = Path(__file__).resolve().parents[1]
    cfg = read_skill_config(root / "configs" / "skills" / f"{name}.yaml")
    d, m = cfg["data"], cfg["model"]
    spec = SkillSpec(name, tuple(d["objects"]), tuple(d.get("free_parameters") or ()), tuple(d["frames"]))
    kw = {}
    if m.get("ridge"):
        kw["ridge"] = Regularization(**m["ridge"]).ridge_for(ROBOT)
    if m.get("condition_regularization"):
        kw["condition_regularization"] = ConditionRegularization(**m["condition_regularization"])
    if m.get("candidates"):
        kw["candidates"] = tuple(m["candidates"])
    skill, _ = Skill.fit(spec, data.load(root / "assets" / "demos" / f"{name}.npz"),
                         subsample=int(d.get("subsample", 10)), tol=float(m.get("tol", 1e-3)),
                         max_iter=int(cfg["trainer"].get("max_epochs", 100)), **kw)
    return skill


@pytest.fixture(scope="session")
def library():
    """The five skills trained once per test session from assets/demos and configs/skills."""
    return {n: train_shipped_skill(n) for n in SKILL_NAMES}


@pytest.fixture(scope="session")
def task1_skills_dir(tmp_path_factory):
    """Task 1's skills (grasp_top, translate, drop) fitted once per session with Skill.fit's
    defaults from the shipped demonstrations and saved as skill files (for plan.py runs)."""
    from pathlib import Path

    from tptorch import data
    from tptorch.skill import Skill, SkillSpec

    root = Path(__file__).resolve().parents[1]
    out = tmp_path_factory.mktemp("task1_skills")
    for name in ("grasp_top", "translate", "drop"):
        spec = SkillSpec.from_config(root / "configs" / "skills" / f"{name}.yaml")
        skill, _ = Skill.fit(spec, data.load(root / "assets" / "demos" / f"{name}.npz"))
        skill.save(out / f"{name}.skill")
    return out


@pytest.fixture(scope="module")
def env():
    """A PyBullet scene of the shipped configuration, one per test module (tests reset it)."""
    from tptorch.sim import SimEnv

    e = SimEnv()
    yield e
    e.close()


@pytest.fixture(scope="session")
def config():
    """The shipped scene configuration (configs/scene.yaml)."""
    from tptorch.experiments.scenes import load_config

    return load_config("configs/scene.yaml")


@pytest.fixture(autouse=True)
def _ieee_subnormals():
    """train.py's main flushes subnormal floats to zero for speed (a process-wide CPU flag); tests
    that call it in-process must not leave that flag to later tests (hypothesis refuses to draw
    floats with it set)."""
    yield
    torch.set_flush_denormal(False)
