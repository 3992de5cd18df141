"""Shared command-line plumbing: `--config path[:arg]` (ml_collections config file, dotted
`--config.a.b=v` overrides) and `--workdir`, the two flags every command takes."""
from __future__ import annotations

import importlib.util
import logging
import sys
from pathlib import Path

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

    app.run(_main, flags_parser=_parse_flags)


def _parse_flags(argv):
    """absl's flag parsing, with a bad flag (an unknown config key or variant, a value of the
    wrong type) reported as one `error:` line instead of absl's traceback of the config file."""
    try:
        return flags.FLAGS(argv)
    except flags.Error as e:
        lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
        why = next((ln for ln in reversed(lines) if "Error: " in ln), lines[0] if lines else type(e).__name__)
        flag = lines[0].split(":", 1)[0] if lines else ""
        print(f"error: {flag}: {why}" if flag and flag not in why else f"error: {why}", file=sys.stderr)
        sys.exit(2)
    except (AttributeError, KeyError) as e:  # ml_collections: an override of a key the config lacks
        inner = e
        while inner.args and isinstance(inner.args[0], BaseException):
            inner = inner.args[0]
        text = " ".join(str(inner.args[0] if inner.args else inner).split())
        key = text.split("'")[1] if text.count("'") >= 2 else ""
        bad = next((a.split("=")[0] for a in argv[1:] if key and a.split("=")[0].endswith("." + key)), "--config")
        print(f"error: {bad}: no such config key ({text})", file=sys.stderr)
        sys.exit(2)


def notebook_config(default: str, argv: list[str] | None = None):
    """A notebook's config, through the same channel as the jobs: `--config FILE[:arg]` and
    `--config.key=value` on the command line when run as a script, else `default` (a config file
    path[:arg]) when opened in Jupyter, whose kernel arguments are not the notebook's."""
    if argv is None:
        argv = [] if "ipykernel" in (sys.argv[0] if sys.argv else "") else sys.argv[1:]
    fv = flags.FlagValues()
    args = ["notebook", *argv]  # sys_argv: the overrides config_flags defines are read from these
    try:
        config_flags.DEFINE_config_file("config", default, "configuration file (path[:arg])", flag_values=fv,
                                        lock_config=True, sys_argv=args)
        rest = fv(args)
    except (flags.Error, AttributeError, KeyError) as e:  # a bad flag; an override of a key the config lacks
        text = " ".join(str(e).replace("\\n", " ").split())
        raise SystemExit(f"error: {text}") from None
    if len(rest) > 1:
        raise SystemExit(f"error: unexpected arguments {rest[1:]} (the notebook takes --config and --config.key=value)")
    return fv.config


def load_module(path, name: str | None = None):
    """The Python file at `path` as a module (a config file, a notebook read by a test), without
    putting its folder on sys.path; a missing file is an error that names it."""
    path = Path(path)
    spec = importlib.util.spec_from_file_location(name or f"_largead_{path.stem}", path)
    if spec is None or not path.is_file():
        raise ValueError(f"{path}: no such Python file")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def config_from_file(spec: str, root=None):
    """`get_config(arg)` of the config file named by "path[:arg]" (the jobs' --config syntax),
    the path taken relative to `root` when given."""
    path, _, arg = str(spec).partition(":")
    mod = load_module(Path(root) / path if root is not None else path)
    return mod.get_config(arg) if arg else mod.get_config()
