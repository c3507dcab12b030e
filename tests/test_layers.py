"""The architecture's one-way layers: pure math never imports I/O, and nothing
in the library imports the CLI."""

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src" / "agrumi"
#: arrays in, arrays out: these never read or write files
PURE_MATH = ["geometry.py", "camera.py", "imu.py", "events.py", "evaluation.py", "fusion.py", "fusion_rl.py", "compiled.py", "clocksync.py", "flow.py", "verdict.py", "sim/motion.py", "sim/raycast.py", "sim/imu_synth.py"]
IO_MODULES = {"io", "video", "cli", "pipeline", "av", "yaml", "typer", "rich"}


def imported(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            mod = (node.module or "").split(".")
            names |= {m for m in mod if m} | {a.name for a in node.names}
    return names


def test_pure_math_modules_do_no_io():
    for rel in PURE_MATH:
        bad = imported(SRC / rel) & IO_MODULES
        assert not bad, f"{rel} imports {bad}"
        text = (SRC / rel).read_text()
        assert "open(" not in text and ".read_text(" not in text, rel


def test_only_the_cli_imports_typer_and_nothing_imports_the_cli():
    for path in SRC.rglob("*.py"):
        if path.name in ("cli.py", "__main__.py"):
            continue
        names = imported(path)
        assert "cli" not in names and "typer" not in names, path


#: the stages and algorithms: the file formats are a leaf below all of them
STAGES = {"segment", "rig", "localize", "track", "export", "evaluate", "pipeline", "cli", "realdata", "config", "calibrate", "stages", "batch", "report",
          "fusion", "fusion_rl", "compiled", "clocksync", "verdict", "markers", "detection", "events", "flow", "sim", "gopro", "plots"}


def test_the_io_package_is_a_leaf_that_holds_every_format():
    modules = sorted((SRC / "io").glob("*.py"))
    assert {p.stem for p in modules} >= {"files", "calibrations", "imu_files", "trajectories", "stage_files", "umi_files", "lerobot_files"}
    for path in modules:
        bad = imported(path) & STAGES
        assert not bad, f"io/{path.name} imports {bad}"
    # a format read or written outside the package would be a second place for it
    for path in SRC.rglob("*.py"):
        if "io" in path.relative_to(SRC).parts[:1]:
            continue
        text = path.read_text()
        for call in ("json.load(", "json.dump(", "yaml.safe_load(", "pickle.load(", "np.loadtxt("):
            assert call not in text, f"{path.relative_to(SRC)} calls {call}: file formats live in agrumi.io"
