#!/usr/bin/env bash
# Test-only system dependency: headless Chromium for tests/test_report_screenshot.py (Debian package
# `chromium`). Idempotent: does nothing when a chromium binary is already on PATH. Without it the
# screenshot tests skip with a reason; nothing else needs it.
set -u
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
