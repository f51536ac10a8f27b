"""Every line of the checkout's Python files fits in LINE_LIMIT columns (Google style, 100).

The files are the checkout's git-tracked *.py (`git ls-files`); where git cannot say (no git, or
not a git checkout), every *.py under FALLBACK_DIRS. A failure names each file:line and its
length. The files are read, never imported.
"""

from __future__ import annotations

import pathlib
import subprocess

ROOT = pathlib.Path(__file__).resolve().parents[1]
LINE_LIMIT = 100
FALLBACK_DIRS = ('cftrack_jax', 'benchmarks', 'studies', 'tests')


def python_files() -> list[pathlib.Path]:
  """The git-tracked *.py files of the checkout, or those under FALLBACK_DIRS without git."""
  try:
    out = subprocess.run(['git', 'ls-files', '-z', '--', '*.py'], cwd=ROOT, capture_output=True,
                         check=True).stdout.decode()
  except (OSError, subprocess.CalledProcessError):
    out = ''
  files = [ROOT / name for name in out.split('\0') if name]
  if not files:
    files = [path for folder in FALLBACK_DIRS for path in (ROOT / folder).rglob('*.py')]
  return sorted(path for path in files if path.is_file())


def test_no_line_is_longer_than_the_limit():
  files = python_files()
  assert len(files) > 100   # the walk saw the checkout
  long = [f'{path.relative_to(ROOT)}:{number}: {len(line)} characters (limit {LINE_LIMIT})'
          for path in files
          for number, line in enumerate(path.read_text(encoding='utf-8').splitlines(), 1)
          if len(line) > LINE_LIMIT]
  assert not long, '\n'.join(long)
