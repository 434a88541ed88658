"""``python -m tptorch.warmup``: compiles the numba kernels ahead of first use (scripts/test.sh runs
it before the suite)."""

import pytest

from tptorch import _kernels, warmup
from tptorch.settings import NUMERICS


def test_jobs_must_be_positive(capsys):
    with pytest.raises(SystemExit) as e:
        warmup.main(["--jobs", "0"])
    assert e.value.code == 2 and "--jobs" in capsys.readouterr().err


def test_disabled_kernels_are_reported_and_nothing_runs(monkeypatch, capsys):
    monkeypatch.setattr(NUMERICS, "compiled_kernels", False)
    monkeypatch.setattr(warmup, "GROUPS", ())  # would fail if anything ran
    assert warmup.main(["--jobs", "1"]) == 0
    assert "not in use" in capsys.readouterr().err


@pytest.mark.skipif(not _kernels.AVAILABLE, reason="numba missing")
def test_every_group_runs_and_is_reported_in_one_process(capsys):
    # In this process the kernels load from numba's disk cache (the suite's warm-up compiled them).
    assert warmup.main(["--jobs", "1"]) == 0
    err = capsys.readouterr().err.splitlines()
    assert [line.split(":")[1].strip() for line in err[:-1]] == [name for name, _ in warmup.GROUPS]
    assert err[-1].startswith("warmup: kernels compiled and cached in")
