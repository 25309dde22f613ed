#!/usr/bin/env bash
# open3d loads libusb-1.0 at import time; Debian ships it as libusb-1.0-0.
set -u
if ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  exit 0
fi
echo "mvs_pipeline: open3d needs the system library libusb-1.0 (Debian package libusb-1.0-0); installing it."
SUDO=""
[ "$(id -u)" -ne 0 ] && command -v sudo >/dev/null && SUDO="sudo"
if command -v apt-get >/dev/null; then
  $SUDO apt-get install -y -q libusb-1.0-0 >/dev/null || { $SUDO apt-get update -q >/dev/null && $SUDO apt-get install -y -q libusb-1.0-0 >/dev/null; }
fi
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  echo "mvs_pipeline: could not install libusb-1.0; install it with your package manager (e.g. 'apt-get install libusb-1.0-0')." >&2
  exit 1
fi
echo "mvs_pipeline: libusb-1.0 installed."
