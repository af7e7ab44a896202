"""The pipeline's user-facing error: printed as is, without a traceback, exit code 2."""


class PipelineError(Exception):
    """A user-facing error: printed as is, without a traceback, exit code 2."""
