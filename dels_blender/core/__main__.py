"""The core CLI: python -m dels_blender.core reconstruct ..."""
import sys

from .cli import main

sys.exit(main())
