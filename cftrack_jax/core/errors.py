"""The project's errors: bad input, which the command line prints as one line.

Every error the project raises on purpose derives from `CftrackError`: a data file, config,
checkpoint, detections or results file, weights file or command that cannot be used, the
message naming which and why. `cftrack` (cftrack_jax/cli) prints any of them as
`cftrack <command>: error: <message>` with exit status 2 (`cftrack --debug ...`: the
traceback), and nothing else. Each module keeps its own subclass (config_util.ConfigError,
checkpoint.CheckpointError, ...), most of them also a ValueError or RuntimeError as before, for
callers that catch those.
"""

from __future__ import annotations


class CftrackError(Exception):
  """Bad input the project refuses (the message names the file, field or value, and why)."""


class DataError(CftrackError, ValueError):
  """A dataset file or record, or a training batch, that cannot be used.

  `DataError(path, field, problem)`: the message `path: field: problem` (the dataset readers:
  a table, point cloud, image or cache file and its field); `DataError(message)`: the message
  as given (the trainer: a batch that does not fit the run, a failing data iterator).
  """

  def __init__(self, path: str, field: str | None = None, problem: str | None = None):
    super().__init__(path if field is None else f'{path}: {field}: {problem}')
    self.path, self.field, self.problem = path, field, problem
