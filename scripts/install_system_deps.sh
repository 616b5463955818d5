#!/usr/bin/env bash
# Debian packages for headless MuJoCo rendering (EGL on Mesa, OSMesa as the fallback) and the
# FFmpeg libraries torchcodec loads (without them lerobot falls back to PyAV). Installs only what
# is missing; needs root or sudo for that.
set -eu
packages="libegl1 libegl-mesa0 libgl1-mesa-dri libosmesa6 libavcodec59 libavformat59 libavutil57 libswscale6 libswresample4 libavdevice59 libavfilter8"
missing=""
for p in $packages; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing="$missing $p"
done
[ -z "$missing" ] && exit 0
if ! command -v apt-get >/dev/null 2>&1; then
  echo "warning: not a Debian system; install EGL/Mesa and FFmpeg 5 libraries yourself:$missing" >&2
  exit 0
fi
SUDO=""
[ "$(id -u)" -ne 0 ] && SUDO="sudo"
echo "installing system packages:$missing"
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -qq || true
$SUDO apt-get install -y -qq --no-install-recommends $missing
