"""The id pattern of bridges, cameras, targets and units: a Zenoh key chunk, a Parquet partition value, a file name.

One pattern everywhere (site config, key expressions, store partitions), so an id that one part accepts no other
part rejects.
"""

from __future__ import annotations

import re

ID_REGEX = r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$"
"""1-64 characters of letters, digits, ``_``, ``.``, ``-``, starting with a letter or digit."""

ID_PATTERN = re.compile(ID_REGEX.replace("$", r"\Z"))
""":data:`ID_REGEX` compiled; ``\\Z`` so that a trailing newline does not pass."""
