#!/usr/bin/env bash
# Regenerate requirements/lock.txt: the exact stack (every transitive
# dependency) that the recipes, the tests, CI and the README's commands install.
#
#   bash scripts/lock.sh                      # newest releases pyproject's ranges allow
#   bash scripts/lock.sh 'mujoco==4.0.1' ...  # the same, with some packages held back
#
# It resolves in a throw-away venv (torch first, pinned to the CPU build, as
# scripts/with_venv.sh does), records `pip freeze` there, and replaces the lock
# atomically. Re-run the test suite and the committed reports after a change.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
python="${PYTHON:-python3}"
torch_spec="torch==2.13.0"
lock="$root/requirements/lock.txt"
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT

"$python" -m venv "$tmp/venv"
"$tmp/venv/bin/python" -m pip install -q --upgrade pip >&2
"$tmp/venv/bin/python" -m pip install -q "$torch_spec" >&2
# a non-editable install of the project, so that freeze lists only its dependencies;
# from a copy of the work tree, so that the build leaves nothing in it
mkdir "$tmp/src"
(cd "$root" && git ls-files -co --exclude-standard -z | tar --null -T - -cf - | tar -xf - -C "$tmp/src")
"$tmp/venv/bin/python" -m pip install -q "$tmp/src[test,ray]" "$@" >&2
{
    echo "# The exact stack of the recipes, tests, CI and README commands (CPython $("$tmp/venv/bin/python" -c 'import sys; print("%d.%d" % sys.version_info[:2])'), $(uname -s) $(uname -m))."
    echo "# Installed as constraints by scripts/with_venv.sh; pyproject.toml keeps the ranges a library user needs."
    echo "# Regenerate with: bash scripts/lock.sh${*:+ $*}"
    # torch's local label (+cpu) names the wheel this machine has; the version is the pin
    "$tmp/venv/bin/python" -m pip freeze --all --exclude-editable \
        | grep -v -i -E '^(torchrl-grrl|pip|setuptools|wheel)(==| @)' \
        | sed -E 's/^(torch==[0-9.]+)\+[a-z0-9]+$/\1/'
} > "$lock.tmp"
mv "$lock.tmp" "$lock"
echo "[lock] wrote $lock ($(grep -c '==' "$lock") pins)" >&2
