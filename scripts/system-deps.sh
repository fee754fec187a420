#!/usr/bin/env bash
# Debian packages the project needs: Mesa (EGL/OSMesa) so MuJoCo renders headless on the CPU.
# Idempotent: packages already present are skipped, and nothing runs when all are there.
set -euo pipefail
packages=(libegl1 libgl1 libosmesa6 libglx-mesa0 libgles2
  # ESU firmware (firmware/esu) and its emulator harness (firmware/test), for tests/firmware.
  make gcc libc6-dev pkgconf gcc-avr avr-libc binutils-avr simavr libsimavr-dev libelf-dev)
missing=()
for p in "${packages[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
[ ${#missing[@]} -eq 0 ] && exit 0
if [ "$(id -u)" -ne 0 ]; then
  if command -v sudo >/dev/null 2>&1; then SUDO=sudo; else
    echo "system-deps: missing Debian packages: ${missing[*]} (run as root or install them)" >&2
    exit 1
  fi
else SUDO=; fi
echo "system-deps: installing ${missing[*]}"
$SUDO apt-get update -qq
DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
