"""The folder READMEs stay true: every top-level folder has one that lists its modules, and the nodes' generated
Inputs / Outputs / Parameters tables match the code (``deploy/gen_readmes.py --check``), so a change to a node's
declaration, its arguments or the key table that is not carried into its README fails here with the command that
fixes it. Nothing starts: the generator reads class attributes and parsers only.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
FIX = "run: .venv/bin/python deploy/gen_readmes.py"
# Top-level folders that are not Python packages but still get a README (the packages are found below).
OTHER_FOLDERS = ("deploy", "tests", "bench", "checkpoints", "results")


@pytest.fixture(scope="module")
def gen():
    spec = importlib.util.spec_from_file_location("gen_readmes", REPO / "deploy" / "gen_readmes.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # its dataclass looks its module up there
    try:
        spec.loader.exec_module(mod)
        yield mod
    finally:
        del sys.modules[spec.name]


def _packages() -> list[Path]:
    return sorted(p.parent for p in REPO.glob("*/__init__.py"))


def _stale_names(stale: dict[Path, str], root: Path = REPO) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in stale)


def _copy(root: Path, gen) -> dict[str, Path]:
    """The READMEs with generated regions, up to date, under ``root`` (whatever state the repository's are in)."""
    out = {}
    for folder, region in gen.regions().items():
        src, dst = REPO / folder / "README.md", root / folder / "README.md"
        dst.parent.mkdir(parents=True)
        dst.write_text(gen.updated(src.read_text(), region, src))
        out[folder] = dst
    return out


def test_the_generated_tables_match_the_code(gen):
    stale = gen.stale()
    assert not stale, f"out of date: {', '.join(_stale_names(stale))} ({FIX})"


def test_every_top_level_folder_has_a_readme():
    folders = [p.name for p in _packages()] + list(OTHER_FOLDERS)
    assert len(_packages()) >= 9  # the layers of tests/test_import_rules.py: nothing silently dropped
    missing = [f for f in folders if not (REPO / f / "README.md").is_file()]
    assert not missing, f"folders without a README.md: {missing}"


@pytest.mark.parametrize("package", [p.name for p in _packages()])
def test_a_package_readme_lists_every_module(package):
    text = (REPO / package / "README.md").read_text()
    unlisted = [p.name for p in sorted((REPO / package).glob("*.py")) if f"`{p.name}`" not in text]
    assert not unlisted, f"{package}/README.md has no line for {unlisted}: add one to its map of files"


def test_every_node_of_the_process_list_has_a_section(gen):
    """The router, the four mocks and their four bridges, the pipeline's nodes, the expert and the safety driver."""
    found = {(n.process, n.variant, n.folder) for n in gen.nodes()}
    for device in ("whill", "gnss", "imu", "camera"):
        assert (device, "mock", "drivers_mock") in found and (device, "real", "drivers") in found
    for name in ("localization", "inference", "actuator", "monitor"):
        assert (name, None, "nodes") in found
    assert {("expert", None, "drivers_mock"), ("safety", None, "drivers_mock"), ("router", None, "bus")} <= found
    text = gen.regions()["nodes"]
    assert "### localization: `python -m nodes.localization`" in text
    assert "| `gnss` | `gnss.fix` (`sensor/gnss/fix`) | GnssFix v1 |" in text  # the input, joined with the key
    assert "| `--min-fix` | {none, float, fixed} | `float` |" in text  # the parameter, from add_args
    assert "| `--name` |" not in text  # the shared flags are bus/README.md's, linked
    assert "[the flags every node takes](../bus/README.md#flags-every-node-takes)" in text


def test_a_changed_declaration_names_its_readme(gen, monkeypatch, tmp_path):
    from nodes.localization import LocalizationCore

    _copy(tmp_path, gen)
    monkeypatch.setattr(LocalizationCore, "outputs", ("route.local", "sim.pose"))
    assert _stale_names(gen.stale(tmp_path), tmp_path) == ["nodes/README.md"]


def test_a_changed_key_names_every_readme_that_shows_it(gen, monkeypatch, tmp_path):
    from bus import keys as K

    _copy(tmp_path, gen)
    monkeypatch.setitem(K.BY_NAME, "gnss.fix", dataclasses.replace(K.BY_NAME["gnss.fix"], stale_s=0.7))
    # localization consumes it; the mock GNSS and the u-blox bridge publish it
    assert _stale_names(gen.stale(tmp_path), tmp_path) == [
        "drivers/README.md", "drivers_mock/README.md", "nodes/README.md"]


def test_a_changed_argument_names_its_readme(gen, monkeypatch, tmp_path):
    import drivers.whill as bridge

    _copy(tmp_path, gen)
    own = bridge.add_args

    def more(p: argparse.ArgumentParser) -> None:
        own(p)
        p.add_argument("--new-option", type=float, default=1.0, help="a new option")

    monkeypatch.setattr(bridge, "add_args", more)
    assert _stale_names(gen.stale(tmp_path), tmp_path) == ["drivers/README.md"]


def test_check_names_the_stale_readme_and_write_repairs_only_the_region(gen, tmp_path, capsys):
    readmes = _copy(tmp_path, gen)
    path = readmes["nodes"]
    good = path.read_text()
    head = good.split(gen.BEGIN)[0]
    path.write_text(good.replace("| `--min-fix` | {none, float, fixed} | `float` |", "| `--min-fix` | str | `fixed` |"))
    before = path.read_text()

    assert gen.main(["--check", "--root", str(tmp_path)]) == 1
    out = capsys.readouterr().out
    assert out.strip() == f"stale: nodes/README.md ({FIX})"
    assert path.read_text() == before  # check changes nothing

    path.write_text(before.replace(head, head + "A line written by hand above the region stays.\n"))
    assert gen.main(["--root", str(tmp_path)]) == 0
    assert capsys.readouterr().out.strip() == "wrote nodes/README.md"
    assert path.read_text() == good.replace(head, head + "A line written by hand above the region stays.\n")
    assert not list(path.parent.glob("*.tmp"))  # the atomic write left no temporary file
    assert gen.main(["--check", "--root", str(tmp_path)]) == 0


def test_a_readme_without_the_region_gets_it_appended(gen, tmp_path, capsys):
    readmes = _copy(tmp_path, gen)
    readmes["bus"].write_text("# bus/\n\nWritten by hand.\n")
    assert gen.main(["--root", str(tmp_path)]) == 0
    text = readmes["bus"].read_text()
    assert text.startswith("# bus/\n\nWritten by hand.\n\n## Nodes\n\n" + gen.BEGIN)
    assert "### router: `python -m nodes router`" in text and text.endswith(gen.END + "\n")


@pytest.mark.parametrize("broken, reason", [
    (lambda b, e: f"{b}\nno end\n", "without"),
    (lambda b, e: f"{e}\n", "without"),
    (lambda b, e: f"{b}\n{e}\n{b}\n{e}\n", "more than one generated region"),
])
def test_broken_markers_are_named(gen, tmp_path, capsys, broken, reason):
    readmes = _copy(tmp_path, gen)
    readmes["drivers"].write_text(broken(gen.BEGIN, gen.END))
    assert gen.main(["--check", "--root", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "drivers/README.md" in err and reason in err


def test_a_missing_readme_is_named(gen, tmp_path, capsys):
    readmes = _copy(tmp_path, gen)
    readmes["drivers_mock"].unlink()
    assert gen.main(["--check", "--root", str(tmp_path)]) == 2
    assert "drivers_mock/README.md: missing" in capsys.readouterr().err
