#!/usr/bin/env bash
# One install command for MonoGAE (called by `make install`).
#
# Idempotent: every step is skipped when what it installs is already there.
#   1. torch:  an installed torch is kept; otherwise torch==2.13.0 (CPU) is installed.
#              GPU users: install a CUDA build of torch first (see README), it is kept.
#   2. mmcv:   2.1.0 with compiled ops (mmcv._ext).  Kept if it imports with its ops;
#              otherwise pip may take a matching wheel found through PIP_FIND_LINKS,
#              else it is built from source (setuptools<82, ninja, MMCV_WITH_OPS=1,
#              --no-build-isolation; CUDA ops when nvcc and a CUDA torch exist).
#   3. mmengine 0.10.7, mmdet 3.3.0, mmdet3d 1.4.0 and the pinned requirements.
#   4. this project in editable mode.
# Ends with a one-line summary.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python}
PIP="$PY -m pip --disable-pip-version-check"
say() { echo "[install] $*"; }

have() { $PY - "$@" <<'PYEOF' >/dev/null 2>&1
import sys, importlib
importlib.import_module(sys.argv[1])
PYEOF
}

# 1. torch
if have torch; then
  say "torch $($PY -c 'import torch;print(torch.__version__)') already installed: kept"
else
  say "installing torch==2.13.0"
  $PIP install -q "torch==2.13.0"
fi

# 2. mmcv with ops
if $PY -c 'import mmcv, mmcv._ext; assert mmcv.__version__ == "2.1.0"' >/dev/null 2>&1; then
  say "mmcv 2.1.0 with compiled ops already installed: kept"
else
  $PIP install -q "setuptools<82" ninja wheel packaging
  # A wheel found through PIP_FIND_LINKS (e.g. a local cache) is preferred; pip only
  # builds from source when none matches.  --no-build-isolation lets the build see
  # the installed torch; MMCV_WITH_OPS=1 compiles mmcv._ext.
  say "installing mmcv==2.1.0 with ops (a matching wheel if pip finds one, else a from-source build: ~11 min on 2 cores)"
  MMCV_WITH_OPS=1 MAX_JOBS=${MAX_JOBS:-$(nproc)} $PIP install -q --no-build-isolation \
      --prefer-binary "mmcv==2.1.0"
  $PY -c 'import mmcv._ext' || { echo "[install] ERROR: mmcv installed without compiled ops" >&2; exit 1; }
fi

# 3. OpenMMLab stack and requirements
if $PY -c 'import mmengine, mmdet, mmdet3d, scipy, threadpoolctl, numba, nuscenes, lyft_dataset_sdk, cv2, pytest
assert mmengine.__version__ == "0.10.7" and mmdet.__version__ == "3.3.0" and mmdet3d.__version__ == "1.4.0"' >/dev/null 2>&1; then
  say "mmengine, mmdet, mmdet3d and requirements already installed: kept"
else
  say "installing mmengine, mmdet, mmdet3d and requirements"
  grep -v '^mmdet3d' requirements.txt > /tmp/monogae_req_$$.txt
  $PIP install -q -r /tmp/monogae_req_$$.txt
  rm -f /tmp/monogae_req_$$.txt
  $PIP install -q --no-deps "mmdet3d==1.4.0"
  # nuscenes-devkit / lyft may pull opencv-python (GUI build) or numpy 2: re-pin.
  # Both wheels ship the same cv2 package: removing one breaks the other, so the
  # headless build is reinstalled after the GUI build is removed.
  if $PIP show -q opencv-python >/dev/null 2>&1; then
    $PIP uninstall -q -y opencv-python
    $PIP install -q --force-reinstall --no-deps "opencv-python-headless<4.12"
  fi
  $PIP install -q "numpy<2" "opencv-python-headless<4.12"
fi

# 4. the project
if $PY -c 'import monogae, os, sys; sys.exit(0 if os.path.realpath(monogae.__file__).startswith(os.path.realpath("projects")) else 1)' >/dev/null 2>&1; then
  say "monogae already installed in editable mode: kept"
else
  say "installing monogae in editable mode"
  $PIP install -q --no-deps --no-build-isolation -e .
fi

$PY - <<'PYEOF'
import torch, mmcv, mmdet, mmdet3d
try:
    import mmcv._ext  # noqa: F401
    ops = 'yes'
except Exception:
    ops = 'no'
print(f'[install] summary: torch {torch.__version__} | mmcv {mmcv.__version__} (ops {ops}) | '
      f'mmdet {mmdet.__version__} | mmdet3d {mmdet3d.__version__} | '
      f'CUDA available: {torch.cuda.is_available()}')
PYEOF
