#!/usr/bin/env bash
# Set up scope_torch on a fresh Debian machine: system library, .venv, CPU torch, the package,
# every Python release pinned by requirements.lock.txt.
# Usage: bash scripts/setup.sh [EXTRAS]   e.g. "test" or "test,bench" (default: none)
set -euo pipefail
cd "$(dirname "$0")/.."
extras="${1:-}"

# System packages: pytorch-volumetric imports open3d, which needs libusb-1.0; the fast path
# (scope_torch.fast) compiles a C++ extension once, which needs a C++ compiler and Python's
# headers (without them scope_torch runs its eager path, with the same results, slower).
need=()
ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0' || need+=(libusb-1.0-0)
command -v g++ >/dev/null 2>&1 || need+=(g++)
python3 - <<'PY' || need+=(python3-dev)
import os, sys, sysconfig
sys.exit(0 if os.path.exists(os.path.join(sysconfig.get_paths()["include"], "Python.h")) else 1)
PY
if [ "${#need[@]}" -gt 0 ]; then
  sudo_=""
  [ "$(id -u)" -eq 0 ] || sudo_="sudo"
  $sudo_ apt-get update -qq
  $sudo_ env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need[@]}"
fi

# Disk: the environment (CPU torch, open3d, the test oracle's pinocchio) takes about 3.5 GiB and
# pip unpacks wheels beside it; say so plainly instead of failing inside pip with ENOSPC.
need_kib=$((5 * 1024 * 1024))
for d in . "${TMPDIR:-/tmp}"; do
  free_kib=$(df -Pk "$d" | awk 'NR == 2 {print $4}')
  if [ -n "$free_kib" ] && [ "$free_kib" -lt "$need_kib" ] && [ ! -x .venv/bin/python ]; then
    echo "setup.sh: $(cd "$d" && pwd) has $((free_kib / 1024)) MiB free; a fresh .venv needs about 5 GiB" \
         "(free some space, e.g. old clones or pip's cache, and rerun)" >&2
    exit 1
  fi
done
[ -x .venv/bin/python ] || python3 -m venv .venv
# Every release comes from the lock (requirements.lock.txt, refreshed by scripts/update-lock),
# used as a constraints file: a fresh machine installs exactly what CI tested.
lock=requirements.lock.txt
.venv/bin/pip install -q "pip==26.3.1"
# Pinned CPU build (also in the lock): an unpinned torch pulls a multi-GB CUDA build.
.venv/bin/pip install -q -c "$lock" torch==2.13.0
if [ -n "$extras" ]; then
  .venv/bin/pip install -q -c "$lock" -e ".[${extras}]"
else
  .venv/bin/pip install -q -c "$lock" -e .
fi
# Build (or load from $SCOPE_TORCH_CACHE) the fast path's C++ kernels once, here, so that the
# first estimator call does not pay for the compile; a failure only means the eager path.
.venv/bin/python -c "from scope_torch import fast; i = fast.build_info(); print('scope_torch.fast:', 'built/loaded in %.1f s' % i['load_s'] if i['available'] else 'unavailable (eager path): %s' % i['error'])"
echo "scope_torch installed in .venv (releases from $lock)"
