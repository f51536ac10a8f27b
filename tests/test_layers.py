"""The package's import layers: a lower layer never imports a higher one.

Every module under cftrack_jax/ is parsed with `ast` (nothing is imported). Each import of a
cftrack_jax package, at module level or inside a function (a lazy import is a dependency all the
same), and each importlib.import_module / __import__ of a literal name, must go to the importing
module's own package or to a lower layer of LAYERS; the packages of one layer import each other
only where PEERS lists it. The root package (cftrack_jax/__init__.py) is below every layer: it
imports none of them. benchmarks/ and studies/ sit above the package: nothing under cftrack_jax/
imports them, except cli.checkout_module, which imports the module named by its argument (the CLI
reaches benchmarks and studies through it, lazily); a dynamic import anywhere else is refused,
since its target cannot be checked. A failure names the file, the line and the import.
"""

from __future__ import annotations

import ast
import dataclasses
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGE = 'cftrack_jax'

# Lowest first. A package imports its own modules and those of lower layers.
LAYERS = (
    ('core',),
    ('data',),
    ('model',),
    ('nuscenes',),
    ('tracking',),
    ('detections',),
    ('configs',),
    ('training',),
    ('interop', 'evaluation', 'viz'),
    ('cli',),
)
# Imports between the packages of one layer: (importing module, imported package) -> why.
PEERS = {
    ('cftrack_jax.evaluation.demo', 'interop'): 'the reference checkpoint is checked by '
                                                'import_weights.sha256, the project file hash',
    ('cftrack_jax.evaluation.demo', 'viz'): 'the demo ends with pictures of its tracks',
}
CHECKOUT = ('benchmarks', 'studies')   # above the package, run from a checkout
# The dynamic imports: (module, function): the command line's, of its own subcommands'
# modules (cftrack_jax/cli/<command>.py) and of the checkout's benchmarks/ and studies/.
DYNAMIC = {('cftrack_jax.cli', 'checkout_module'), ('cftrack_jax.cli', 'command_module')}

LEVEL = {name: i for i, layer in enumerate(LAYERS) for name in layer}


@dataclasses.dataclass(frozen=True)
class Import:
  """One import of a module: where it stands, what it names and how it reads in the source."""
  path: str         # the importing file, relative to the checkout
  line: int
  module: str       # the importing module (dotted)
  function: str     # the enclosing function ('' at module level)
  target: str       # the imported module (dotted); '' for a dynamic import
  text: str         # the statement as written


def module_name(path: pathlib.Path, root: pathlib.Path) -> str:
  parts = path.relative_to(root).with_suffix('').parts
  return '.'.join(parts[:-1] if parts[-1] == '__init__' else parts)


def package_of(module: str) -> str | None:
  """'cftrack_jax.tracking.scene' -> 'tracking'; 'cftrack_jax.cli' -> 'cli'; the root -> ''."""
  parts = module.split('.')
  if parts[0] != PACKAGE:
    return None
  return parts[1] if len(parts) > 1 else ''


def imports(source: str, path: str, module: str, is_package: bool = False) -> list[Import]:
  """Every import in `source` (the module `module`, a package's __init__ if is_package)."""
  tree = ast.parse(source, path)
  lines = source.splitlines()
  out = []

  def add(node, function, target):
    text = ' '.join(lines[node.lineno - 1:node.end_lineno]).strip()
    out.append(Import(path, node.lineno, module, function, target, ' '.join(text.split())))

  def resolve(node: ast.ImportFrom) -> str:
    if not node.level:
      return node.module or ''
    base = module.split('.')
    base = base[:len(base) - node.level + (1 if is_package else 0)]
    return '.'.join(base + ([node.module] if node.module else []))

  def visit(node, function):
    for child in ast.iter_child_nodes(node):
      inner = function
      if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
        inner = f'{function}.{child.name}' if function else child.name
      if isinstance(child, ast.Import):
        for alias in child.names:
          add(child, function, alias.name)
      elif isinstance(child, ast.ImportFrom):
        base = resolve(child)
        for alias in child.names:   # `from pkg import sub` imports pkg.sub when it is a module
          add(child, function, f'{base}.{alias.name}' if base == PACKAGE else base)
      elif isinstance(child, ast.Call) and _is_dynamic_import(child.func):
        arg = child.args[0] if child.args else None
        literal = isinstance(arg, ast.Constant) and isinstance(arg.value, str)
        add(child, function, arg.value if literal else '')
      visit(child, inner)

  visit(tree, '')
  return out


def _is_dynamic_import(func) -> bool:
  if isinstance(func, ast.Name):
    return func.id in ('__import__', 'import_module')
  return isinstance(func, ast.Attribute) and func.attr == 'import_module'


def violation(imp: Import) -> str | None:
  """Why `imp` breaks the layers, or None."""
  where = f'{imp.path}:{imp.line}: {imp.text}'
  if not imp.target:
    if (imp.module, imp.function.split('.')[0]) in DYNAMIC:
      return None
    return f'{where} -- a dynamic import, whose target cannot be checked'
  top = imp.target.split('.')[0]
  if top in CHECKOUT:
    return (f'{where} -- imports {top}/, which is above the package (reach it through '
            'cli.checkout_module)')
  src, dst = package_of(imp.module), package_of(imp.target)
  if dst is None or dst == src:
    return None
  if dst == '':
    if src == '':
      return None
    return None if imp.target == PACKAGE else f'{where} -- imports the root package'
  if dst not in LEVEL:
    return f'{where} -- imports cftrack_jax.{dst}, which LAYERS does not place'
  if src == '':
    return f'{where} -- the root package imports cftrack_jax.{dst}'
  if LEVEL[dst] < LEVEL[src]:
    return None
  if LEVEL[dst] == LEVEL[src] and (imp.module, dst) in PEERS:
    return None
  kind = 'its peer' if LEVEL[dst] == LEVEL[src] else 'the higher layer'
  return (f'{where} -- {src} (layer {LEVEL[src]}) imports {kind} {dst} (layer {LEVEL[dst]})'
          + (f' in {imp.function}()' if imp.function else ''))


def package_imports() -> list[Import]:
  out = []
  for path in sorted((ROOT / PACKAGE).rglob('*.py')):
    out += imports(path.read_text(), str(path.relative_to(ROOT)), module_name(path, ROOT),
                   path.name == '__init__.py')
  return out


def test_every_package_has_a_layer():
  on_disk = {p.parent.name for p in (ROOT / PACKAGE).glob('*/__init__.py')}
  on_disk |= {p.stem for p in (ROOT / PACKAGE).glob('*.py') if p.stem != '__init__'}
  assert on_disk == set(LEVEL), (sorted(on_disk - set(LEVEL)), sorted(set(LEVEL) - on_disk))


def test_no_lower_layer_imports_a_higher_one():
  found = package_imports()
  assert len(found) > 200   # the walk saw the package
  bad = [v for v in map(violation, found) if v]
  assert not bad, '\n'.join(bad)


def test_peers_and_the_dynamic_import_are_used():
  """PEERS and DYNAMIC list what the package does, nothing more."""
  found = package_imports()
  used = {(i.module, package_of(i.target)) for i in found if i.target}
  assert set(PEERS) <= used, sorted(set(PEERS) - used)
  dynamic = {(i.module, i.function.split('.')[0]) for i in found if not i.target}
  assert dynamic == DYNAMIC


@pytest.mark.parametrize('source,module,expect', [
    ('from cftrack_jax.training import trainer', 'cftrack_jax.tracking.scene',
     'tracking (layer 4) imports the higher layer training (layer 7)'),
    ('def f():\n  from cftrack_jax import cli', 'cftrack_jax.core.types',
     'core (layer 0) imports the higher layer cli (layer 9) in f()'),
    ('from cftrack_jax.viz import render', 'cftrack_jax.interop.torch_file',
     'interop (layer 8) imports its peer viz (layer 8)'),
    ('import studies.association', 'cftrack_jax.cli', 'imports studies/'),
    ('from benchmarks import suite', 'cftrack_jax.evaluation.track', 'imports benchmarks/'),
    ("import importlib\nimportlib.import_module('cftrack_jax.cli')", 'cftrack_jax.data.cache',
     'data (layer 1) imports the higher layer cli'),
    ('import importlib\ndef g(n):\n  return importlib.import_module(n)', 'cftrack_jax.data.cache',
     'a dynamic import'),
    ('from ..training import state', 'cftrack_jax.model.losses',
     'model (layer 2) imports the higher layer training'),
    ('from cftrack_jax import viz', 'cftrack_jax', 'the root package imports cftrack_jax.viz'),
])
def test_the_check_names_file_line_and_import(source, module, expect):
  path = module.replace('.', '/') + '.py'
  [message] = [v for v in map(violation, imports(source, path, module)) if v]
  assert message.startswith(f'{path}:') and expect in message, message
  first = [i for i in imports(source, path, module)][-1]
  assert f':{first.line}: {first.text} -- ' in message


@pytest.mark.parametrize('source,module', [
    ('from cftrack_jax.core import types', 'cftrack_jax.tracking.scene'),
    ('from cftrack_jax.tracking import camera', 'cftrack_jax.tracking.scene'),
    ('from . import camera', 'cftrack_jax.tracking.scene'),
    ('from cftrack_jax.viz import render', 'cftrack_jax.evaluation.demo'),
    ('import cftrack_jax', 'cftrack_jax.evaluation.demo'),
    ('import importlib\ndef checkout_module(name):\n  return importlib.import_module(name)',
     'cftrack_jax.cli'),
])
def test_allowed_imports_pass(source, module):
  path = module.replace('.', '/') + '.py'
  assert not [v for v in map(violation, imports(source, path, module)) if v]
