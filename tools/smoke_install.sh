#!/usr/bin/env bash
# A plain install, as a user gets it: build the wheel, install it without extras into a fresh virtual
# environment, run `ds-registration demo` and `ds-registration register` there (outside the source tree),
# and fail on a non-zero exit, a Python traceback, or a WARNING line in stderr.
#
#   tools/smoke_install.sh [WORKDIR]   # WORKDIR keeps the venv, outputs and logs
#
# torch is installed first and pinned (an unpinned torch pulls a multi-GB CUDA build); pip's configured
# find-links serve the CPU wheel where the machine has one.
set -euo pipefail
repo="$(cd "$(dirname "$0")/.." && pwd)"
work="${1:-}"
# a temporary work folder is removed after a pass and kept, for its logs, after a failure
[ -n "$work" ] || { work="$(mktemp -d -t ds_smoke.XXXXXX)"; trap '[ $? -eq 0 ] && rm -rf "$work"' EXIT; }
mkdir -p "$work"
work="$(cd "$work" && pwd)"
python="${PYTHON:-python3}"
torch_pin="torch==$(sed -n 's/^ *"torch==\([^"]*\)".*/\1/p' "$repo/pyproject.toml")"
started=$SECONDS

say() { echo "[smoke-install] $*"; }

# check NAME LOG EXIT_CODE: the run must exit 0 and print no traceback and no WARNING on stderr
check() {
    local name=$1 log=$2 rc=$3 bad=0
    if [ "$rc" -ne 0 ]; then say "FAIL $name: exit code $rc"; bad=1; fi
    if grep -q "Traceback (most recent call last)" "$log"; then say "FAIL $name: a Python traceback"; bad=1; fi
    if grep -n "WARNING" "$log"; then say "FAIL $name: a WARNING line (above)"; bad=1; fi
    if [ "$bad" -ne 0 ]; then say "stderr of $name ($log):"; tail -n 40 "$log"; exit 1; fi
    say "ok   $name"
}

# logged CMD...: run an install step with its output in pip.log, shown only if it fails
logged() {
    "$@" >>"$work/pip.log" 2>&1 || { say "FAIL: $*"; tail -n 40 "$work/pip.log"; exit 1; }
}

say "work folder $work"
rm -rf "$work/dist" "$work/venv" "$work/run" "$work/pip.log"
say "building the wheel"
logged "$python" -m pip wheel --no-deps -w "$work/dist" "$repo"
wheel="$(ls "$work"/dist/ds_registration-*.whl)"

say "fresh venv; $torch_pin first, then $(basename "$wheel") without extras (pip's output: $work/pip.log)"
"$python" -m venv "$work/venv"
pip=("$work/venv/bin/python" -m pip --disable-pip-version-check)
logged "${pip[@]}" install "$torch_pin"
logged "${pip[@]}" install "$wheel"
logged "${pip[@]}" check

mkdir -p "$work/run"
cd "$work/run"  # not the source tree: the installed package must be the one imported
export DS_REGISTRATION_CACHE="$work/run/cache"
bin="$work/venv/bin"

set +e
"$bin/ds-registration" demo -o demo 2>demo.stderr
check "ds-registration demo" demo.stderr $?
"$bin/python" - <<'EOF' 2>template.stderr
import trimesh
from ds_registration.assets.template import load_human_template

t = load_human_template()
trimesh.Trimesh(t.vertices, t.faces, process=False).export("template.ply")
EOF
check "write the shipped template" template.stderr $?
"$bin/ds-registration" register demo/scan_mesh.ply template.ply -o registered 2>register.stderr
check "ds-registration register" register.stderr $?
set -e
for f in deformed_template.ply correspondences.npz result.json registration.png; do
    [ -s "registered/$f" ] || { say "FAIL register wrote no registered/$f"; exit 1; }
done
say "passed in $((SECONDS - started)) s"
