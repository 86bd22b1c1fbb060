#!/usr/bin/env bash
# Makes (once) the pinned Python virtualenv of a reference script and prints its interpreter's path.
#
#   usage: bash scripts/ref-venv.sh NAME REQUIREMENTS
#   e.g.   PY=$(bash scripts/ref-venv.sh ref-cluster crates/calico-cluster/benches/reference/requirements.txt)
#
# The environment is <target>/py/NAME, beside the oracle tests' environments (calico-testkit's PythonEnv):
# <target> is $CARGO_TARGET_DIR when it is an absolute path, else the workspace's target/. It is created with
# `python3 -m venv` ($PYTHON3 picks another interpreter; the pins are for CPython 3.11 on x86-64 Linux) and
# filled with `pip install -r REQUIREMENTS`; the file's pins (its lines without comments and blanks) mark it
# finished, so a later call with the same pins only prints the path, and changed pins install again. References
# with the same pins share one NAME (the PyTorch references of calico-contrast and calico-models both use
# ref-torch; a tidy test keeps the pins of files that share a name equal). pip's output goes to stderr, the
# path alone to stdout. Concurrent calls wait on a lock file beside the folder.
set -euo pipefail

if [[ $# -ne 2 ]]; then
    echo "usage: bash scripts/ref-venv.sh NAME REQUIREMENTS" >&2
    exit 2
fi
name=$1
requirements=$2
if [[ -z "$name" || "$name" == "." || "$name" == ".." || "$name" == */* ]]; then
    echo "ref-venv: the environment name must be a plain folder name, got '$name'" >&2
    exit 2
fi
if [[ ! -f "$requirements" ]]; then
    echo "ref-venv: no requirements file at '$requirements'" >&2
    exit 2
fi
requirements=$(cd "$(dirname "$requirements")" && pwd)/$(basename "$requirements")

root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
target=$root/target
if [[ -n "${CARGO_TARGET_DIR:-}" && "$CARGO_TARGET_DIR" == /* ]]; then
    target=$CARGO_TARGET_DIR
fi
mkdir -p "$target/py"
dir=$target/py/$name
python=$dir/bin/python
marker=$dir/.calico-ref-venv

exec 9>"$target/py/$name.lock"
if command -v flock >/dev/null; then
    flock 9
fi
pins=$(grep -v -E '^[[:space:]]*(#|$)' "$requirements" || true)
if [[ -x "$python" && -f "$marker" ]] && [[ "$(cat "$marker")" == "$pins" ]]; then
    echo "$python"
    exit 0
fi
base=${PYTHON3:-python3}
version=$("$base" -c 'import sys; print("%d.%d" % sys.version_info[:2])')
if [[ "$version" != "3.11" ]]; then
    echo "ref-venv: warning: $base is Python $version; the pins in $requirements were resolved for 3.11" >&2
fi
echo "ref-venv: creating $dir from $requirements" >&2
rm -f "$marker"
if [[ ! -x "$python" ]]; then
    "$base" -m venv "$dir" >&2
fi
"$python" -m pip install --quiet --disable-pip-version-check --only-binary=:all: -r "$requirements" >&2
printf '%s\n' "$pins" >"$marker"
echo "$python"
