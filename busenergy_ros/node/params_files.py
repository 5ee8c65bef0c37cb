"""Which sections of ROS 2 parameters files apply to a node, and why a change is refused.

No rclpy here (plain YAML and strings), so the rules are tested without DDS.

Sections follow rcl's rules: a key is a node's fully qualified name; a key without a leading
``/`` is taken from the root (``estimator`` = ``/estimator``, which does *not* apply to
``/bus_17/estimator``); ``*`` stands for one name token and ``/**`` for any number of them.

* an **own** section names this node (``/bus_17/estimator``, ``/**/estimator``): an unknown key
  in it is an error (a typo in this bus's configuration);
* a **shared** section ends in a wildcard (``/**``, ``/bus_17/*``): it is shared with other
  nodes, so a key this node does not know is only a warning (another node may use it);
* any other section does not apply; when a required parameter is missing, the error names the
  sections that did not match, so ``estimator:`` under ``-r __ns:=/bus_17`` says why.
"""
from __future__ import annotations

import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from busenergy_ros.core.params import flatten_yaml_params

OWN, SHARED, OTHER = 'own', 'shared', 'other'


def _pattern(key: str) -> re.Pattern[str]:
    """Regular expression of a parameters-file section key (rcl wildcards ``*``, ``**``)."""
    path = key if key.startswith('/') else '/' + key
    parts = []
    for token in path.split('/')[1:]:
        if token == '**':
            parts.append('(?:/[^/]+)*')
        else:
            parts.append('/' + re.escape(token).replace(r'\*', '[^/]*'))
    return re.compile(''.join(parts) + r'\Z')


def section_kind(key: str, fqn: str) -> str:
    """:data:`OWN`, :data:`SHARED` or :data:`OTHER` for section ``key`` and node ``fqn``."""
    if not isinstance(key, str) or not _pattern(key).match(fqn):
        return OTHER
    last = key.rstrip('/').split('/')[-1]
    return SHARED if '*' in last else OWN


@dataclass
class FileSections:
    """The sections of some parameters files, classified for one node.

    Attributes:
        fqn: The node's fully qualified name.
        names: Parameter name -> kinds of the sections that set it.
        not_matching: ``(file, section key)`` of the sections that do not apply.
        unreadable: Files that could not be read as YAML mappings (rcl reports those).
    """

    fqn: str
    names: dict[str, set[str]] = field(default_factory=dict)
    not_matching: list[tuple[Path, str]] = field(default_factory=list)
    applying: list[tuple[Path, str]] = field(default_factory=list)
    unreadable: list[Path] = field(default_factory=list)

    @classmethod
    def read(cls, files: Sequence[Path], fqn: str) -> FileSections:
        """Read every file (YAML errors are left to rcl, which refuses such a file itself)."""
        import yaml

        from busenergy_ros.core.params import load_ros_yaml
        out = cls(fqn=fqn)
        for path in files:
            try:  # typed as rcl types it, like every other reader of the file
                doc = load_ros_yaml(Path(path).read_text(encoding='utf-8'))
            except (OSError, ValueError, yaml.YAMLError):
                out.unreadable.append(Path(path))
                continue
            if not isinstance(doc, dict):
                out.unreadable.append(Path(path))
                continue
            for key, section in doc.items():
                tree = section.get('ros__parameters') if isinstance(section, dict) else None
                if not isinstance(tree, dict):
                    continue
                kind = section_kind(str(key), fqn)
                if kind == OTHER:
                    out.not_matching.append((Path(path), str(key)))
                    continue
                out.applying.append((Path(path), str(key)))
                for name in flatten_yaml_params(tree):
                    out.names.setdefault(name, set()).add(kind)
        return out

    def shared_only(self, names: Iterable[str]) -> list[str]:
        """Those of ``names`` set only by shared (wildcard) sections."""
        return sorted(n for n in names if self.names.get(n) == {SHARED})

    def mismatch_hint(self) -> str:
        """Why a parameter may be missing: the sections that did not match this node."""
        if not self.not_matching:
            return ''
        listed = ', '.join(f'"{key}:" in {path.name}' for path, key in self.not_matching)
        return (f' (this node is {self.fqn}; the section(s) {listed} do not apply to it: '
                f'name it "{self.fqn}:" or share it as "/**:")')


#: Why a start-up parameter cannot change at run time, by name prefix (first match wins).
_WHY = (
    ('vehicle.', 'the vehicle model (and the online adaptation around it) is built once at '
                 'start-up'),
    ('powertrain.', 'the powertrain model and its loss map are built once at start-up'),
    ('environment.', 'the vehicle model is built once at start-up'),
    ('route.', 'the route grade is computed when the route is loaded (set route_file again '
               'to reload it)'),
    ('estimator.', 'the streaming filter and the trip integrals depend on it'),
    ('adaptation.', 'the recursive least-squares prior and memory are set at start-up'),
    ('inputs.', 'the subscriptions are created at start-up'),
)


def refusal_reason(name: str) -> str:
    """The reason given when start-up parameter ``name`` is set at run time."""
    why = next((text for prefix, text in _WHY if name.startswith(prefix)),
               'it is read once at start-up')
    return (f'{name} cannot change at run time: {why}; restart the node with the new value '
            f'(run-time parameters: see README "Parameters")')
