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


def _walk_module():
    sys.path.insert(0, str(ROOT / "experiments"))
    import measure_config_walk

    return measure_config_walk


def test_the_config_walk_counts_what_a_reader_follows(tmp_path):
    """A planted package: main.run passes the config to a same-file helper (no climb), to a
    function of another module by name and by module attribute, to a classmethod of an imported
    class, through a dispatch table's function and lambda; a sub-block (config.data) is not
    followed. Expected by hand: 6 climbs (the lambda's call into helpers too), 4 files, 7 functions.
    """
    pkg = tmp_path / "largead_jax"
    (pkg / "stage").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "stage" / "__init__.py").write_text("from .helpers import leaf\n")
    (pkg / "stage" / "helpers.py").write_text(
        "def leaf(cfg):\n    return cfg.x\n\n\ndef other(config):\n    return leaf(config)\n\n\n"
        "def block(data_cfg):\n    return data_cfg\n")
    (pkg / "spec.py").write_text(
        "class Spec:\n    @classmethod\n    def of(cls, config):\n        return cls()\n")
    (pkg / "jobs.py").write_text(
        "from .stage import helpers\n\n\ndef job_a(config):\n    return helpers.block(config.data)\n\n\n"
        "TABLE = {'a': job_a, 'b': lambda c: helpers.other(c)}\n")
    (pkg / "main.py").write_text(
        "from .stage import leaf\nfrom .stage import helpers\nfrom .spec import Spec\nfrom .jobs import TABLE\n\n\n"
        "def _local(config):\n    return config\n\n\n"
        "def run(config):\n    _local(config)\n    leaf(config)\n    helpers.other(config)\n"
        "    Spec.of(config)\n    job = TABLE[config.job]\n    job(config)\n")
    w = _walk_module()
    got = w.walk(w.load_package(tmp_path))
    climbs = {(f"{a[0]}.{a[1]}", f"{b[0]}.{b[1]}") for a, b in got["_climbs"]}
    p = "largead_jax"
    assert climbs == {(f"{p}.main.run", f"{p}.stage.helpers.leaf"), (f"{p}.main.run", f"{p}.stage.helpers.other"),
                      (f"{p}.main.run", f"{p}.spec.Spec.of"), (f"{p}.main.run", f"{p}.jobs.job_a"),
                      (f"{p}.main.run", f"{p}.jobs.TABLE[1].0"), (f"{p}.jobs.TABLE[1].0", f"{p}.stage.helpers.other")}
    assert (got["files"], got["functions"], got["unresolved calls"]) == (4, 7, 0)
    assert got["_files"] == sorted(f"{p}/{f}" for f in ("main.py", "stage/helpers.py", "spec.py", "jobs.py"))


def test_the_whole_config_climbs_at_most_half_as_often_as_before_the_specs():
    """Layout 2's measure: the config walk from main.run (experiments/measure_config_walk.py)
    found 67 climbs at 2f59302; at most half of them remain."""
    w = _walk_module()
    got = w.walk(w.load_package(ROOT))
    assert got["climbs"] <= 67 // 2, "\n".join(f"{a} -> {b}" for a, b in got["_climbs"])
