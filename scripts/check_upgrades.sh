#!/usr/bin/env bash
# Does the project still work on the newest releases of its dependencies?
#
#   bash scripts/check_upgrades.sh [pytest args]     # e.g. -x, or tests/envs
#
# Builds a fresh venv (.venv-upgrades, or $GRRL_UPGRADE_VENV) with the newest
# releases that pyproject.toml's ranges allow (no lock; torch stays the CPU
# build of the lock), prints every package whose version differs from
# requirements/lock.txt, then runs the default test suite there and exits with
# its status. What to do when it fails: README, "Keeping up with releases".
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="${GRRL_UPGRADE_VENV:-$root/.venv-upgrades}"
rm -rf "$venv"
GRRL_VENV="$venv" GRRL_LOCK=none bash "$root/scripts/with_venv.sh" python - "$root/requirements/lock.txt" <<'PY'
import re, sys
from importlib.metadata import distributions

norm = lambda n: re.sub(r"[-_.]+", "-", n).lower()
locked = {}
for line in open(sys.argv[1]):
    m = re.match(r"^([A-Za-z0-9_.-]+)==(\S+)", line)
    if m:
        locked[norm(m.group(1))] = m.group(2)
have = {norm(d.metadata["Name"]): d.version for d in distributions()}
moved = sorted((n, locked.get(n, "-"), v) for n, v in have.items()
               if n in locked and locked[n] != v.split("+")[0] or n not in locked and n not in ("pip", "setuptools", "wheel", "torchrl-grrl"))
print(f"[check_upgrades] {len(moved)} packages differ from the lock" + (":" if moved else ""))
for n, old, new in moved:
    print(f"    {n:28s} {old:>14s} -> {new}")
PY
set +e
GRRL_VENV="$venv" GRRL_LOCK=none bash "$root/scripts/with_venv.sh" python -m pytest -q "$@"
status=$?
set -e
if [ "$status" -ne 0 ]; then
    echo "[check_upgrades] the suite fails on the newest releases (pytest exit $status): see README, 'Keeping up with releases'." >&2
else
    echo "[check_upgrades] the suite passes on the newest releases; 'bash scripts/lock.sh' moves the lock to them." >&2
fi
exit "$status"
