"""The error every dataset reader raises for input it cannot read: RLDS, LeRobot, TFRecord, video files.

A `DatasetError` is a ValueError, so the stages and the CLI report it in one line (exit 2) like any other
bad input. Its message starts with the file or dataset directory and names the episode, record, camera or
field; `skip_invalid` turns one episode's DatasetError into a counted skip (lap/data/shards/blocks.py).
"""

from __future__ import annotations

import struct
import zlib

from PIL import Image


class DatasetError(ValueError):
    """A dataset file is missing, unreadable, corrupt, or contradicts the dataset's metadata."""


IMAGE_ERRORS = (OSError, SyntaxError, ValueError, EOFError, struct.error, zlib.error, Image.DecompressionBombError)
"""What Pillow raises for a corrupt image: OSError (truncated, unidentified), SyntaxError (broken PNG chunks),
ValueError, EOFError, struct.error and zlib.error (damaged headers and streams), DecompressionBombError."""
