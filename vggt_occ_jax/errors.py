"""The errors that point at what the user gave: a file, a config value, a sample, a run folder.

Their messages name the file, key or sample at fault. The command-line entry points print them as one line on
stderr and exit with status 2 (`vggt_occ_jax.cli`); any other exception is a bug and keeps its traceback.
"""


class UserError(Exception):
  """A problem with the user's input, described by its message."""


class BadFileError(UserError, ValueError):
  """A file that exists but cannot be read as what it should be (truncated, corrupt, another format)."""
