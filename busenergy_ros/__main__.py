"""``python -m busenergy_ros <tool> [args...]``: the same tools ``ros2 run`` starts."""
from __future__ import annotations

import importlib
import sys

TOOLS = {
    'estimator': 'busenergy_ros.node.estimator_node',
    'replay': 'busenergy_ros.tools.replay',
    'diagnose': 'busenergy_ros.tools.diagnose',
    'fit_coastdown': 'busenergy_ros.tools.fit_coastdown',
    'fit_loss_map': 'busenergy_ros.tools.fit_loss_map',
    'fleet': 'busenergy_ros.tools.fleet',
    'learn_route': 'busenergy_ros.tools.learn_route',
}

USAGE = 'usage: python -m busenergy_ros {' + ','.join(TOOLS) + '} [args...]'


def main(argv: list[str] | None = None) -> int:
    """Dispatch to a tool's ``main(argv)``; exit 2 with usage on an unknown tool."""
    args = sys.argv[1:] if argv is None else list(argv)
    if not args or args[0] in ('-h', '--help'):
        print(USAGE)
        return 0 if args else 2
    name, rest = args[0], args[1:]
    if name not in TOOLS:
        print(f'busenergy_ros: unknown tool {name!r}; {USAGE}', file=sys.stderr)
        return 2
    module = importlib.import_module(TOOLS[name])
    return int(module.main(rest) or 0)


if __name__ == '__main__':
    sys.exit(main())
