"""The main job: demonstrations → train → plan → execute → summary (not built yet)."""

import sys


def main() -> int:
    print(
        "tptorch pipeline: not built yet — training, planning and execution land with the "
        "skill-model, planning and execution issues. Run `bash scripts/test.sh` for the tests.",
        file=sys.stderr,
    )
    return 2


if __name__ == "__main__":
    raise SystemExit(main())
