"""Shared command-line plumbing: `--config path[:arg]` (ml_collections config file, dotted
`--config.a.b=v` overrides) and `--workdir`, the two flags every command takes."""
from __future__ import annotations

import logging

from absl import app, flags
from ml_collections import config_flags


def run(fn, extra_flags=None):
    """Define the common flags (plus `extra_flags(flags)`), then call fn(config, workdir, FLAGS)."""
    config = config_flags.DEFINE_config_file("config", None, "configuration file (path[:arg])", lock_config=True)
    flags.DEFINE_string("workdir", None, "output folder (checkpoints, metrics, prepared data)")
    flags.mark_flags_as_required(["config", "workdir"])
    if extra_flags is not None:
        extra_flags(flags)

    def _main(argv):
        if len(argv) > 1:
            raise app.UsageError(f"unexpected arguments: {argv[1:]}")
        logging.getLogger().setLevel(logging.INFO)
        fn(config.value, flags.FLAGS.workdir, flags.FLAGS)

    app.run(_main)
