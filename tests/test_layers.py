"""The layers contract of pyproject.toml holds: every stage imports only the stages before it in
the data flow (import-linter, the `lint-imports` command)."""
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
    assert "1 kept, 0 broken" in r.stdout


def test_an_import_against_the_flow_breaks_the_contract(tmp_path):
    """The contract is live: a copy of the package where the data stage imports the train stage fails."""
    shutil.copytree(ROOT / "largead_jax", tmp_path / "largead_jax", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    frame = tmp_path / "largead_jax" / "data" / "frame.py"
    frame.write_text(frame.read_text() + "\nfrom ..train import loop  # noqa: E402,F401\n")
    r = subprocess.run([sys.executable, "-c", "import sys; sys.path.insert(0, '.'); "
                        "from importlinter.cli import lint_imports_command; lint_imports_command()"],
                       cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert r.returncode != 0 and "largead_jax.data.frame -> largead_jax.train.loop" in r.stdout, r.stdout[-3000:]
