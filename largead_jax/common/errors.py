"""The one base of the failures a user is expected to meet and fix: a bad config, bad data, a
busy workdir, a damaged checkpoint. Each subclass keeps its builtin base as well (ValueError,
RuntimeError, ...), so callers catching those keep working; the command line prints any
ExpectedError as one `error:` line (main.reported_errors) instead of a traceback."""


class ExpectedError(Exception):
    """A failure whose message names the file or key at fault and the way out."""


class NonFiniteLoss(ExpectedError, FloatingPointError):
    """A training step's loss is NaN or infinite (pretraining and fine-tuning alike); nothing of
    that step is saved."""
