#!/usr/bin/env bash
# make security-check: the keystore of scripts/make_keystore.py against a Fast DDS that has
# DDS Security (the venv's PyPI build has none). Debian 12's Fast DDS 2.9 packages are
# downloaded and unpacked into DIR (not installed system-wide), then the security tests run
# with LB_SECURE_FASTDDS=DIR/usr. Usage: scripts/secure_fastdds.sh DIR PYTHON
set -euo pipefail
dir="$1"; py="$2"
pkgs=(libfastrtps2.9 libfastrtps-dev libfastcdr1 libfastcdr-dev libfoonathan-memory0.7.2
      libfoonathan-memory-dev libtinyxml2-9 libtinyxml2-dev libasio-dev)
command -v apt-get >/dev/null || { echo "security-check: needs apt-get (Debian/Ubuntu)" >&2; exit 1; }
command -v g++ >/dev/null || { echo "security-check: needs g++ (apt-get install g++)" >&2; exit 1; }
if [ ! -f "$dir/.unpacked" ]; then
  mkdir -p "$dir/debs"
  ( cd "$dir/debs" && { apt-get download "${pkgs[@]}" 2>/dev/null \
      || { apt-get update -qq && apt-get download "${pkgs[@]}"; }; } )
  for d in "$dir"/debs/*.deb; do dpkg-deb -x "$d" "$dir"; done
  touch "$dir/.unpacked"
fi
LB_SECURE_FASTDDS="$dir/usr" "$py" -m pytest -q -rs test/nodes/test_security.py
