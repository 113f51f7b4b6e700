"""The import direction the README's layout section shows: inside `abc_core`, a stage imports only from the
stages before it (codec → formats → sim → training cache → data → models → train → eval → dagger → robot → report
→ demo); `abc_core` and `catalog` import no Prefect, `tasks` or `flows`; `tasks` import no `flows`."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# (module prefix, stage): the longest matching prefix decides a module's stage
STAGES = [
    ("abc_core", 0),  # the vocabulary every stage shares: layout, episode, workspace, plots
    ("abc_core.video.decode", 1), ("abc_core.video.encode", 1), ("abc_core.video.letterbox", 1),  # codec
    ("abc_core.formats", 2),
    ("abc_core.sim", 3),  # writes its demonstrations in the recorder format
    ("abc_core.video", 4),  # the training cache: frame index, reader, storage
    ("abc_core.data", 5),
    ("abc_core.models", 6),
    ("abc_core.train", 7),
    ("abc_core.eval", 8),
    ("abc_core.dagger", 9),
    ("abc_core.robot", 10),  # the station's nodes, the policy server, deployment
    ("abc_core.report", 11),
    ("abc_core.demo", 12),  # the demo's sizes, over the whole DAG
]


def stage(module: str) -> int:
    matches = [(len(prefix), rank) for prefix, rank in STAGES if module == prefix or module.startswith(prefix + ".")]
    return max(matches)[1]


def imports(path: Path) -> list[str]:
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found += [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.append(node.module)
    return found


def module_name(path: Path) -> str:
    return ".".join(path.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")


def sources(package: str) -> list[Path]:
    return sorted((ROOT / package).rglob("*.py"))


def test_abc_core_stages_import_only_from_earlier_stages():
    wrong = []
    for path in sources("abc_core"):
        me = module_name(path)
        for name in imports(path):
            if name.startswith("abc_core") and stage(name) > stage(me):
                wrong.append(f"{me} (stage {stage(me)}) imports {name} (stage {stage(name)})")
    assert not wrong, "\n".join(wrong)


def test_layers_import_downwards_only():
    forbidden = {"abc_core": ("prefect", "flows", "tasks", "catalog", "abc_cli"),
                 "catalog": ("prefect", "flows", "tasks", "abc_core", "abc_cli"),
                 "tasks": ("flows", "abc_cli")}
    wrong = [f"{module_name(path)} imports {name}" for package, banned in forbidden.items()
             for path in sources(package) for name in imports(path) if name.split(".")[0] in banned]
    assert not wrong, "\n".join(wrong)
