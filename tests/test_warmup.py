"""``python -m tptorch.warmup``: compiles the numba kernels ahead of first use (scripts/test.sh runs
it before the suite)."""

import pytest

from tptorch import _kernels, warmup
from tptorch.settings import NUMERICS


def test_jobs_must_be_positive(capsys):
    assert warmup.main(["--jobs", "0"]) == 2
    assert "--jobs" in capsys.readouterr().err.splitlines()[-1]


def test_disabled_kernels_are_reported_and_nothing_runs(monkeypatch, capsys):
    monkeypatch.setattr(NUMERICS, "compiled_kernels", False)
    def compile_something():
        raise AssertionError("a group ran with the kernels disabled")

    monkeypatch.setattr(warmup, "GROUPS", (("a group", compile_something),))
    assert warmup.main(["--jobs", "1"]) == 0
    assert "not in use" in capsys.readouterr().err


@pytest.mark.skipif(not _kernels.AVAILABLE, reason="numba missing")
def test_every_group_runs_and_is_reported_in_one_process(capsys):
    # In this process the kernels load from numba's disk cache (the suite's warm-up compiled them).
    assert warmup.main(["--jobs", "1"]) == 0
    err = capsys.readouterr().err.splitlines()
    assert [line.split(":")[1].strip() for line in err[:-1]] == [name for name, _ in warmup.GROUPS]
    assert err[-1].startswith("warmup: kernels compiled and cached in")
