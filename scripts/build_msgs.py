#!/usr/bin/env python3
"""Build the lb_consensus_msgs interface package with plain cmake and install it into a venv.

Run with the venv's interpreter (``.venv/bin/python scripts/build_msgs.py``). colcon is not
needed: the ROS 2 Jazzy wheels carry ament_cmake and the rosidl generators. Two fixes are
applied first (see README, "How set-up works"):

1. the wheels' exported CMake files name the interpreter of the machine they were built on;
   those paths are rewritten to this interpreter's include directory and numpy's;
2. the build directory is kept per venv, so a rebuild only reruns what changed.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
import shutil
import subprocess
import sys
import sysconfig

BUILT_ON_INCLUDE = '/opt/python/cp311-cp311/include/python3.11'
BUILT_ON_NUMPY = '/opt/python/cp311-cp311/lib/python3.11/site-packages/numpy/_core/include'


def fix_exported_cmake(prefix: Path) -> int:
    """Rewrite foreign interpreter paths in the venv's exported CMake files; return count."""
    import numpy

    include = sysconfig.get_paths()['include']
    numpy_include = numpy.get_include()
    fixed = 0
    for path in (prefix / 'share').rglob('*.cmake'):
        text = path.read_text(errors='surrogateescape')
        if BUILT_ON_INCLUDE not in text and BUILT_ON_NUMPY not in text:
            continue
        text = text.replace(BUILT_ON_NUMPY, numpy_include).replace(BUILT_ON_INCLUDE, include)
        path.write_text(text, errors='surrogateescape')
        fixed += 1
    return fixed


def run(cmd: list[str], log: Path) -> None:
    with log.open('a') as out:
        out.write('$ ' + ' '.join(cmd) + '\n')
        out.flush()
        result = subprocess.run(cmd, stdout=out, stderr=subprocess.STDOUT)
    if result.returncode != 0:
        tail = log.read_text().splitlines()[-25:]
        sys.stderr.write('\n'.join(tail) + '\n')
        sys.exit(f'build_msgs: "{cmd[0]} {cmd[1]}" failed (exit {result.returncode}); '
                 f'full log: {log}')


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--source', type=Path, default=Path(__file__).resolve().parent.parent
                        / 'msg_defs')
    parser.add_argument('--prefix', type=Path, default=Path(sys.prefix))
    parser.add_argument('--build-dir', type=Path, default=None)
    parser.add_argument('--clean', action='store_true', help='remove the build directory first')
    args = parser.parse_args()

    prefix = args.prefix.resolve()
    build = (args.build_dir or prefix / 'build' / 'lb_consensus_msgs').resolve()
    if args.clean and build.exists():
        shutil.rmtree(build)
    build.mkdir(parents=True, exist_ok=True)
    log = build / 'build.log'
    log.write_text('')

    fixed = fix_exported_cmake(prefix)
    env_python = str(prefix / 'bin' / 'python')
    jobs = str(os.cpu_count() or 2)
    run(['cmake', '-S', str(args.source.resolve()), '-B', str(build),
         f'-DCMAKE_PREFIX_PATH={prefix}', f'-DCMAKE_INSTALL_PREFIX={prefix}',
         f'-DPython3_EXECUTABLE={env_python}', '-DBUILD_TESTING=OFF',
         '-DCMAKE_BUILD_TYPE=Release'], log)
    run(['cmake', '--build', str(build), '-j', jobs], log)
    run(['cmake', '--install', str(build)], log)
    print(f'build_msgs: lb_consensus_msgs installed into {prefix} '
          f'({fixed} exported CMake files fixed)')


if __name__ == '__main__':
    main()
