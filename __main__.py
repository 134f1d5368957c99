"""``python -m scan_to_cad ...`` (runs on the bpy module)."""
import sys

from .addon import interrupts

interrupts.install()  # first: Ctrl-C or SIGTERM from here on gives one line and exit 130 / 143

from .cli import main  # noqa: E402

code = main()
interrupts.ignore()  # the work is done: a late signal must not kill Python's (and Blender's) shutdown
sys.exit(code)
