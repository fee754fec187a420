"""Run ``surgex`` from another checkout (a ``git worktree`` of the commit under evaluation).

The editable install imports the working tree whatever ``PYTHONPATH`` says, so an evaluation
that takes half an hour would pick up every edit made meanwhile. This drops the editable
finder and puts the given checkout first:

    git worktree add /tmp/eval/tree <commit>
    cd /tmp/eval/tree && python /path/to/scripts/surgex_at.py /tmp/eval/tree run trees/... --seed 50

Entry points (the skill registry) still come from the installed distribution's metadata; they
name modules, which then import from the checkout.
"""

import sys

root = sys.argv.pop(1)
sys.meta_path[:] = [f for f in sys.meta_path if "editable" not in getattr(f, "__module__", "")]
sys.path.insert(0, root)
sys.argv[0] = "surgex"
from executive.cli import main  # noqa: E402

sys.exit(main())
