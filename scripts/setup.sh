#!/usr/bin/env bash
# Idempotent set-up: Debian's libllvm19 (for Mitsuba's llvm variant), .venv with torch==2.13.0 (CPU build)
# and the project with its test extras, then the numba kernels compiled (lbf warmup). Fast when already done.
set -euo pipefail
cd "$(dirname "$0")/.."
want_browser=0
want_test_kernels=0
for a in "$@"; do
  [ "$a" = "--browser" ] && want_browser=1
  [ "$a" = "--test-kernels" ] && want_test_kernels=1
done
jobs=$(nproc 2>/dev/null || echo 1)

# --test-kernels: the training filter's kernels in float32 and float64 (what the test suite compiles),
# in one process per core; a few seconds when they are cached. Runs even when the venv is up to date.
warm_test_kernels() {
  [ "$want_test_kernels" = 1 ] || return 0
  echo "setup: compiling the training filter kernels for the tests (lbf warmup --train-variants, $jobs jobs)"
  .venv/bin/lbf warmup -q --jobs "$jobs" --methods --train-variants bilateral bilateral_color nlm \
    --train-dtypes float32 float64 || echo "setup: training-kernel warmup failed; the tests will compile them" >&2
}

apt_install() {
  if [ "$(id -u)" != 0 ]; then echo "setup: need root to apt-get install $*; install them by hand" >&2; return 0; fi
  if [ ! -f /tmp/.lbf-apt-updated ]; then apt-get update -qq && touch /tmp/.lbf-apt-updated; fi
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "$@" >/dev/null
}

if ! ls /usr/lib/*/libLLVM.so.19* >/dev/null 2>&1; then
  echo "setup: installing libllvm19 (Mitsuba's llvm_ad_rgb variant needs LLVM 19)"
  apt_install libllvm19 || echo "setup: libllvm19 unavailable; Mitsuba will fall back to scalar_rgb" >&2
fi
if [ "$want_browser" = 1 ] && ! command -v chromium >/dev/null 2>&1; then
  echo "setup: installing chromium (report tests)"
  apt_install chromium || echo "setup: chromium unavailable; browser tests will be skipped" >&2
fi

PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv"
  "$PY" -m venv .venv
fi
stamp=.venv/.lbf-setup-stamp
digest=$(cat pyproject.toml scripts/setup.sh | sha256sum | cut -c1-16)
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$digest" ] && .venv/bin/python -c "import torch, lbf" 2>/dev/null; then
  warm_test_kernels
  exit 0
fi
echo "setup: installing torch==2.13.0 (CPU) and the project into .venv"
.venv/bin/pip install -q --disable-pip-version-check torch==2.13.0 2>&1 | grep -v '^WARNING: Location' || true
.venv/bin/pip install -q --disable-pip-version-check -e '.[test]' 2>&1 | grep -v '^WARNING: Location' || true
.venv/bin/python -c "import torch, lbf, mitsuba, OpenEXR, onnxruntime, pyoidn, ray"
# Compile the numba kernels of every method once into the user cache (~/.cache/lbf/numba), so the
# first `lbf denoise` does not spend tens of seconds compiling; a no-op when they are cached.
echo "setup: compiling numba kernels into the cache (lbf warmup; minutes once, seconds afterwards)"
.venv/bin/lbf warmup -q --jobs "$jobs" || echo "setup: lbf warmup failed; the first denoise will compile instead" >&2
echo "$digest" > "$stamp"
warm_test_kernels
echo "setup: done (.venv/bin/lbf)"
