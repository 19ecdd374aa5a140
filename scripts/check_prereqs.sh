#!/usr/bin/env bash
# Check what `make setup` needs from the machine; on the first missing piece print one line
# naming it and the Debian package that provides it, and exit 1.
# Usage: scripts/check_prereqs.sh [PYTHON]   (default python3.11)
py="${1:-python3.11}"
missing() { echo "setup: missing $1 (Debian/Ubuntu: apt-get install $2)" >&2; exit 1; }
command -v "$py" >/dev/null 2>&1 || missing "$py" "python3.11"
"$py" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))' 2>/dev/null \
  || missing "Python 3.11 ($py is $("$py" -c 'import sys; print(sys.version.split()[0])' 2>/dev/null))" "python3.11"
"$py" -c 'import venv, ensurepip' >/dev/null 2>&1 || missing "the venv module of $py" "python3.11-venv"
"$py" -c 'import sysconfig, os, sys; sys.exit(not os.path.exists(os.path.join(sysconfig.get_paths()["include"], "Python.h")))' \
  || missing "the Python 3.11 headers (Python.h)" "python3.11-dev"
command -v cmake >/dev/null 2>&1 || missing "cmake" "cmake"
command -v cc >/dev/null 2>&1 || command -v gcc >/dev/null 2>&1 || missing "a C compiler (cc)" "gcc"
command -v c++ >/dev/null 2>&1 || command -v g++ >/dev/null 2>&1 || missing "a C++ compiler (c++)" "g++"
command -v make >/dev/null 2>&1 || missing "make" "make"
exit 0
