#!/usr/bin/env bash
# Installs the Debian packages recon's dependencies load at run time, where they are missing.
# open3d needs libusb-1.0; open3d and VTK load GL/EGL (Mesa) for offscreen work.
set -euo pipefail
packages=(libusb-1.0-0 libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri)
missing=()
for p in "${packages[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if ! command -v dpkg-query >/dev/null 2>&1; then
  ldconfig -p 2>/dev/null | grep -q libusb-1.0.so.0 && exit 0
  echo "recon: cannot check system packages here; install libusb-1.0 and Mesa EGL/GL with your package manager" >&2
  exit 0
fi
[ ${#missing[@]} -eq 0 ] && exit 0
if [ "$(id -u)" -eq 0 ] && command -v apt-get >/dev/null 2>&1; then
  echo "recon: installing system packages: ${missing[*]}"
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq
  apt-get install -y -qq --no-upgrade "${missing[@]}" >/dev/null
elif command -v sudo >/dev/null 2>&1 && sudo -n true 2>/dev/null; then
  echo "recon: installing system packages with sudo: ${missing[*]}"
  sudo apt-get update -qq
  sudo DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-upgrade "${missing[@]}" >/dev/null
else
  echo "recon: missing system packages: ${missing[*]}" >&2
  echo "recon: install them first, e.g.: sudo apt-get install -y ${missing[*]}" >&2
  exit 1
fi
