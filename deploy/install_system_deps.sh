#!/usr/bin/env bash
# System libraries the Python wheels need but do not ship: open3d loads libusb, libGL and libEGL;
# the dashboard tests drive Debian's chromium (/usr/bin/chromium) through playwright.
# Installs them with apt-get when run as root (or with sudo); otherwise says what to install.
set -euo pipefail

missing=()
for lib in libusb-1.0.so.0:libusb-1.0-0 libGL.so.1:libgl1 libEGL.so.1:libegl1; do
  so=${lib%%:*}; pkg=${lib##*:}
  ldconfig -p 2>/dev/null | grep -q "$so" || missing+=("$pkg")
done
[ -x /usr/bin/chromium ] || missing+=(chromium)
[ ${#missing[@]} -eq 0 ] && exit 0

if ! command -v apt-get >/dev/null 2>&1; then
  echo "hostpg: missing system packages (open3d's libraries, chromium for the dashboard tests): ${missing[*]} (install them with your package manager)" >&2
  exit 1
fi
SUDO=""
if [ "$(id -u)" -ne 0 ]; then
  if command -v sudo >/dev/null 2>&1; then SUDO="sudo"; else
    echo "hostpg: run as root or install: apt-get install ${missing[*]}" >&2; exit 1
  fi
fi
echo "hostpg: installing system libraries: ${missing[*]}"
$SUDO apt-get update -qq
DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${missing[@]}" >/dev/null
