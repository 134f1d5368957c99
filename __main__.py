"""``python -m scan_to_cad ...`` (runs on the bpy module)."""
import sys

from .cli import main

sys.exit(main())
