#!/usr/bin/env bash
# Run a command inside the project's virtual environment, creating and
# updating it first. Needs only python3 (>= 3.11, as the lock's numpy 2.4) on PATH.
#   bash scripts/with_venv.sh python -m pytest
# The venv gets the exact stack of requirements/lock.txt (used as pip
# constraints), so a fresh clone installs what the committed results were made
# with. GRRL_VENV picks another venv; GRRL_LOCK=none installs the newest releases
# that pyproject.toml's ranges allow instead (scripts/check_upgrades.sh).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="${GRRL_VENV:-$root/.venv}"
python="${PYTHON:-python3}"
lock="${GRRL_LOCK:-$root/requirements/lock.txt}"

if [ "$lock" = none ]; then
    # torch is held: another release would be a multi-GB CUDA build here
    torch_spec="torch==2.13.0"
    mkdir -p "$venv"
    echo "$torch_spec" > "$venv/.grrl-torch-constraint.txt"
    constraints=(--upgrade --upgrade-strategy eager -c "$venv/.grrl-torch-constraint.txt")
else
    [ -f "$lock" ] || { echo "[with_venv] no lock file at $lock (regenerate: bash scripts/lock.sh)" >&2; exit 2; }
    constraints=(-c "$lock")
    torch_spec="$(grep -E '^torch==' "$lock")" || { echo "[with_venv] $lock pins no torch" >&2; exit 2; }
fi
if [ ! -x "$venv/bin/python" ]; then
    echo "[with_venv] creating $venv" >&2
    "$python" -m venv "$venv"
fi
# Reinstall only when the dependency list or the lock changed.
stamp="$venv/.grrl-installed"
want="$({ cat "$root/pyproject.toml"; [ "$lock" = none ] || cat "$lock"; echo "$lock"; } | sha256sum | cut -d' ' -f1)"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
    if [ "$lock" = none ]; then what="the newest in-range releases"; else what="the stack of $lock"; fi
    echo "[with_venv] installing $torch_spec and the project with $what (first run takes a minute or two)" >&2
    "$venv/bin/python" -m pip install -q --upgrade pip >&2
    # torch first, pinned: an open range would pull a multi-GB CUDA build.
    "$venv/bin/python" -m pip install -q "$torch_spec" >&2
    "$venv/bin/python" -m pip install -q "${constraints[@]}" -e "$root[test,ray]" >&2
    echo "$want" > "$stamp"
fi
export MUJOCO_GL="${MUJOCO_GL:-egl}"
export PATH="$venv/bin:$PATH"
cd "$root"
exec "$@"
