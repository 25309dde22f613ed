#!/usr/bin/env bash
# Test-only dependencies, each idempotent and optional (the tests that need one skip with a reason):
# 1. the Khronos glTF validator (npm package gltf-validator, pinned) in .test_deps/ for
#    tests/export/test_export_models.py, when node and npm are on PATH;
# 2. headless Chromium for tests/report/test_report_screenshot.py and tests/report/test_viewer.py (Debian package
#    `chromium`); nothing is done when a chromium binary is already on PATH.
set -u
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
GLTF_VALIDATOR="gltf-validator@2.0.0-dev.3.10"
if command -v node >/dev/null 2>&1 && command -v npm >/dev/null 2>&1; then
  if [ ! -f "$ROOT/.test_deps/node_modules/gltf-validator/package.json" ]; then
    echo "mvs_pipeline: installing the glTF validator ($GLTF_VALIDATOR) into .test_deps/ for the GLB export test."
    npm install --silent --no-save --no-audit --no-fund --prefix "$ROOT/.test_deps" "$GLTF_VALIDATOR" >/dev/null 2>&1 \
      || echo "mvs_pipeline: could not install $GLTF_VALIDATOR; the GLB validation test will be skipped." >&2
  fi
else
  echo "mvs_pipeline: node/npm not found; the GLB validation test will be skipped (trimesh round trip still runs)."
fi
if command -v chromium >/dev/null 2>&1 || command -v chromium-browser >/dev/null 2>&1; then
  exit 0
fi
echo "mvs_pipeline: the report screenshot tests need headless Chromium (Debian package 'chromium'); installing it."
SUDO=""
[ "$(id -u)" -ne 0 ] && command -v sudo >/dev/null 2>&1 && SUDO="sudo -n"
if command -v apt-get >/dev/null 2>&1; then
  export DEBIAN_FRONTEND=noninteractive
  $SUDO apt-get install -y -q chromium >/dev/null 2>&1 \
    || { $SUDO apt-get update -q >/dev/null 2>&1 && $SUDO apt-get install -y -q chromium >/dev/null 2>&1; }
fi
if ! command -v chromium >/dev/null 2>&1; then
  echo "mvs_pipeline: could not install chromium; the report screenshot tests will be skipped" \
       "(install it with 'apt-get install chromium' to run them)." >&2
  exit 0
fi
echo "mvs_pipeline: chromium installed ($(chromium --version 2>/dev/null | head -n1))."
