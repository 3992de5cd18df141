"""The import contracts of pyproject.toml hold: every stage imports only the stages before it in
the data flow, siblings on one line never import each other, and the losses and the network
stack never import the dataset stages (import-linter, the `lint-imports` command)."""
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).parents[1]


def _lint(cwd):
    exe = shutil.which("lint-imports") or str(Path(sys.executable).with_name("lint-imports"))
    return subprocess.run([exe], cwd=cwd, capture_output=True, text=True, timeout=300)


def test_imports_follow_the_data_flow():
    r = _lint(ROOT)
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-2000:]
    assert "2 kept, 0 broken" in r.stdout


# (file, the import planted in it, the edge import-linter must report)
PLANTED = [("data/frame.py", "from ..train import loop", "largead_jax.data.frame -> largead_jax.train.loop"),
           ("losses.py", "from .data import frame", "largead_jax.losses -> largead_jax.data.frame"),
           ("sparse/ops.py", "from ..superpixels import slic", "largead_jax.sparse.ops -> largead_jax.superpixels.slic"),
           ("models/minkunet.py", "from ..prepared import cache", "largead_jax.models.minkunet -> largead_jax.prepared.cache"),
           ("viz/draw.py", "from .. import ablation", "largead_jax.viz.draw -> largead_jax.ablation")]


def test_each_import_against_the_contracts_is_reported(tmp_path):
    """The contracts are live: in a copy of the package with the imports above planted (against
    the flow, between independent siblings, from the losses into the data), each one is reported
    as an import of its own. One copy and one lint run for all (a run takes seconds)."""
    shutil.copytree(ROOT / "largead_jax", tmp_path / "largead_jax", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    for rel, line, _ in PLANTED:
        f = tmp_path / "largead_jax" / rel
        f.write_text(f.read_text() + f"\n{line}  # noqa: E402,F401\n")
    r = subprocess.run([sys.executable, "-c", "import sys; sys.path.insert(0, '.'); "
                        "from importlinter.cli import lint_imports_command; lint_imports_command()"],
                       cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert r.returncode != 0 and "0 kept, 2 broken" in r.stdout, r.stdout[-3000:]
    # a reported import is a line "- a -> b (l.N)"; the further links of a chain carry no dash
    direct = {ln.strip().lstrip("- ").split(" (l.")[0] for ln in r.stdout.splitlines()
              if ln.strip().startswith("-") and " (l." in ln}
    missing = [edge for *_, edge in PLANTED if edge not in direct]
    assert missing == [], r.stdout[-4000:]
