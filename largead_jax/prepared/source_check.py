"""Before prepare does any work: every source and split the job will read is opened, counted and
its first frame read, so that a missing root or table folder, an empty split or an unreadable
image folder is named in the first seconds instead of after minutes of preparing other splits.

Generated sources (synthetic:*) need no disk and are not read here. A source with
on_error="skip" passes when one of its first SKIP_PROBE frames reads (its bad frames are
prepare's counted skips); when none does, the first error is what is wrong with the source.
"""
from __future__ import annotations

from pathlib import Path

from ..data.readers.common import ReaderError
from ..data.sources import source_kind
from .items import open_source

SKIP_PROBE = 3
VFM_KINDS = ("sam", "seem")   # superpixel kinds read from a source's vfm_dir (superpixels/vfm_files.py)


class SourceError(ReaderError):
    """A configured source cannot be prepared: named with its config key and the way out."""


def _where(key, s) -> str:
    return f"data.sources.{key} ({s.name} at {s.root})"



def check_sources(data_cfg, splits=("train", "val")) -> dict:
    """{(key, split): frames} of every disk source of config.data; raises SourceError on the
    first that cannot be prepared."""
    kinds = set(data_cfg.superpixel_kinds) & set(VFM_KINDS)
    counts = {}
    for key, s in sorted(data_cfg.sources.items()):
        if not source_kind(s.name).on_disk:
            continue
        if kinds and s.vfm_dir and not Path(s.vfm_dir).is_dir():   # unset: config_check names it
            raise SourceError(f"{_where(key, s)}: vfm_dir {s.vfm_dir!r} is not a folder; data.superpixel_kinds "
                              f"{sorted(kinds)} are read from <vfm_dir>/<kind>/ (superpixels/vfm_files.py)")
        for split in splits:
            try:
                src = open_source(s, split)
            except (ReaderError, OSError) as e:
                raise SourceError(f"{_where(key, s)}, split {split!r}: {e}") from None
            counts[key, split] = n = len(src)
            if n == 0:
                raise SourceError(f"{_where(key, s)}: split {split!r} has no frames; {source_kind(s.name).hint}")
            errors = []
            for i in range(min(n, 1 if s.on_error == "raise" else SKIP_PROBE)):
                try:
                    src[i]
                    break
                except (ReaderError, OSError) as e:
                    errors.append(f"{src.item_name(i)}: {e}")
            else:
                raise SourceError(f"{_where(key, s)}, split {split!r}: the first frame{'s' * (len(errors) > 1)} "
                                  f"cannot be read ({'; '.join(errors)})")
    return counts
