"""The layers of docs/ARCHITECTURE.md as a checked fact: which package may import which, what each may
take from outside the project, and which imports may sit inside functions.

Read from the source by tests.import_graph (nothing is imported). A failure names file:line and the rule.
"""

import sys

from tests.import_graph import PACKAGES, ROOT, all_imports, cycles, module_edges, project_imports

NODES = {"capture_node", "solver_node", "viewer"}
BELOW_NODES = {"common", "protocol", "formats"}
# importer -> the packages it may import (docs/ARCHITECTURE.md, "Packages and layers").
ALLOWED_EDGES = {
    "common": set(),
    "protocol": {"common"},
    "formats": {"common", "protocol"},
    "capture_node": BELOW_NODES,
    "solver_node": BELOW_NODES,
    "viewer": BELOW_NODES,
    "trainer": BELOW_NODES,
    "facecap": BELOW_NODES | NODES | {"trainer"},
    "bench": BELOW_NODES | NODES | {"trainer", "facecap"},
}
# Third-party packages a low layer may import; everything else it imports must be the standard library.
THIRD_PARTY = {
    "common": {"click"},
    "protocol": {"click", "msgpack", "numpy", "tqdm", "zmq"},
    "formats": {"av", "cv2", "numpy", "onnxruntime", "pxr"},
}
NEVER_IN_NODES = {"torch"}  # the live nodes run on machines without it
# Ray (the `farm` extra) only where the farm lives, and there only inside functions (LAZY_THIRD_PARTY), so
# `solver-node online | batch` import and run on machines without it.
RAY_ONLY_UNDER = ("solver_node/farm/", "bench/")
# Optional heavy dependencies a machine may lack: the only third-party imports allowed inside functions.
LAZY_THIRD_PARTY = {"torch", "pxr", "depthai", "openvino", "ray", "bpy", "sounddevice"}
# Function-level imports of our own modules, each with its reason. Anything else goes at the top.
LAZY_OWN = {
    # `trainer fit|eval|export|calibrate --help` starts without torch: these modules import it.
    ("trainer/training/cli.py", "trainer.training.export"): "torch",
    ("trainer/training/cli.py", "trainer.training.runs"): "torch",
    ("trainer/training/cli.py", "trainer.training.train"): "torch",
    ("trainer/training/cli.py", "trainer.training.evaluate"): "torch",
    ("trainer/training/cli.py", "trainer.training.quantize"): "torch",
    # The benchmarks make their test models with the trainer; `python -m bench protocol` needs no torch.
    ("bench/soak.py", "trainer.training.export"): "torch",
    ("bench/solver.py", "trainer.training.export"): "torch",
    ("bench/solver.py", "trainer.training.networks"): "torch",
    ("bench/solver.py", "trainer.training.quantize"): "torch",
    ("bench/rig.py", "trainer.training.export"): "torch",
    # `facecap livelink-demo` decodes its capture with pylivelinkface (the dev extra); the CLI starts without it.
    ("facecap/cli.py", "facecap.livelink_demo"): "pylivelinkface",
    # The GPU check exports its model and runs torch reference rows; `python -m bench gpu -h` starts without torch.
    ("bench/gpu.py", "trainer.training.export"): "torch",
    ("bench/gpu.py", "trainer.training.networks"): "torch",
    ("bench/gpu.py", "trainer.training.quantize"): "torch",
}


def edge_violations(root=ROOT) -> list[str]:
    return [
        f"{i.source}:{i.line}: {i.importer} imports {i.module}; {i.importer} may import only "
        f"{sorted(ALLOWED_EDGES[i.importer]) or 'no other facecap package'}"
        for i in project_imports(root)
        if i.importer != i.imported and i.imported not in ALLOWED_EDGES[i.importer]
    ]


def third_party_violations(root=ROOT) -> list[str]:
    bad = []
    for i in all_imports(root):
        top = i.module.split(".")[0]
        if top in PACKAGES or top in sys.stdlib_module_names or top == "__future__":
            continue
        if i.importer in THIRD_PARTY and top not in THIRD_PARTY[i.importer]:
            bad.append(
                f"{i.source}:{i.line}: {i.importer} imports {i.module} (allowed: {sorted(THIRD_PARTY[i.importer])})"
            )
        if i.importer in NODES and top in NEVER_IN_NODES:
            bad.append(f"{i.source}:{i.line}: live node {i.importer} imports {i.module}")
    return bad


def ray_violations(root=ROOT) -> list[str]:
    return [
        f"{i.source}:{i.line}: {i.module} imported outside {list(RAY_ONLY_UNDER)}"
        for i in all_imports(root)
        if i.module.split(".")[0] == "ray" and not str(i.source).startswith(RAY_ONLY_UNDER)
    ]


def nested_violations(root=ROOT) -> list[str]:
    bad = []
    for i in all_imports(root):
        if not i.nested:
            continue
        top = i.module.split(".")[0]
        if top in PACKAGES:
            if (str(i.source), i.module) not in LAZY_OWN:
                bad.append(f"{i.source}:{i.line}: `{i.module}` imported inside a function; move it to the top")
        elif top not in LAZY_THIRD_PARTY:
            bad.append(
                f"{i.source}:{i.line}: `{i.module}` imported inside a function; only {sorted(LAZY_THIRD_PARTY)} "
                "may be (optional heavy dependencies)"
            )
    return bad


def test_every_package_edge_follows_the_layers():
    bad = edge_violations()
    assert not bad, "\n".join(bad)


def test_the_allow_list_covers_every_package():
    assert set(ALLOWED_EDGES) == set(PACKAGES)


def test_low_layers_import_only_their_third_party_packages():
    bad = third_party_violations()
    assert not bad, "\n".join(bad)


def test_ray_is_imported_only_by_the_farm():
    bad = ray_violations()
    assert not bad, "\n".join(bad)


def test_imports_sit_at_the_top_unless_listed():
    bad = nested_violations()
    assert not bad, "\n".join(bad)


def test_no_module_imports_itself_back():
    """Module edges, top-level and function-level imports alike, form no cycle anywhere; in trainer.training
    train, export, evaluate and quantize share trainer.training.data and none imports another back."""
    edges = module_edges()
    assert "trainer.training.data" in edges["trainer.training.export"]
    assert not edges["trainer.training.train"] & {"trainer.training.export", "trainer.training.evaluate"}
    loops = cycles(edges)
    assert not loops, "module import cycles: " + "; ".join(" -> ".join(loop) for loop in loops)


def test_the_cycle_finder_finds_a_cycle_through_a_function_level_import(tmp_path):
    (tmp_path / "trainer" / "training").mkdir(parents=True)
    for package in PACKAGES:
        (tmp_path / package).mkdir(exist_ok=True)
    (tmp_path / "trainer" / "training" / "__init__.py").write_text("")
    (tmp_path / "trainer" / "training" / "train.py").write_text(
        "from trainer.training import data\n\n\ndef fit():\n    from trainer.training.export import export_run\n"
    )
    (tmp_path / "trainer" / "training" / "export.py").write_text("from trainer.training.train import predict\n")
    (tmp_path / "trainer" / "training" / "data.py").write_text("import numpy\n")
    assert cycles(module_edges(tmp_path, "trainer.training")) == [
        ["trainer.training.export", "trainer.training.train", "trainer.training.export"]
    ]


def test_the_lazy_list_holds_no_stale_entry():
    nested = {(str(i.source), i.module) for i in project_imports() if i.nested}
    stale = sorted(set(LAZY_OWN) - nested)
    assert not stale, f"no longer imported inside a function, remove from LAZY_OWN: {stale}"


def test_each_rule_names_the_file_and_line_of_a_breach(tmp_path):
    for package in PACKAGES:
        (tmp_path / package).mkdir()
    (tmp_path / "capture_node" / "sources.py").write_text(
        "import numpy\n\n\ndef synth():\n    from trainer.actordir import load_actor\n    import cv2\n"
    )
    (tmp_path / "formats" / "mesh.py").write_text("import torch\nfrom solver_node.model import SolverModel\n")
    (tmp_path / "solver_node" / "batch.py").write_text("def farm():\n    import ray\n")
    assert sorted(edge_violations(tmp_path)) == [
        "capture_node/sources.py:5: capture_node imports trainer.actordir; capture_node may import only "
        "['common', 'formats', 'protocol']",
        "formats/mesh.py:2: formats imports solver_node.model; formats may import only ['common', 'protocol']",
    ]
    assert third_party_violations(tmp_path) == [
        "formats/mesh.py:1: formats imports torch (allowed: ['av', 'cv2', 'numpy', 'onnxruntime', 'pxr'])"
    ]
    assert ray_violations(tmp_path) == ["solver_node/batch.py:2: ray imported outside ['solver_node/farm/', 'bench/']"]
    assert nested_violations(tmp_path) == [
        "capture_node/sources.py:5: `trainer.actordir` imported inside a function; move it to the top",
        "capture_node/sources.py:6: `cv2` imported inside a function; only "
        f"{sorted(LAZY_THIRD_PARTY)} may be (optional heavy dependencies)",
    ]
