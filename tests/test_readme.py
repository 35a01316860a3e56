"""The README's machine-file example and Python snippet work as written."""

import re
from pathlib import Path

import numpy as np

from model import load_machine, shared_heat_ratio, thermal_modes

README = (Path(__file__).parents[1] / "README.md").read_text()


def test_readme_machine_file_example_loads(tmp_path):
    block = re.search(r"```toml\n(.*?)```", README, re.S).group(1)
    path = tmp_path / "two-disk.toml"
    path.write_text(block)
    system = load_machine(path)
    assert [h.name for h in system.hotspots] == ["seal"]
    assert [p.name for p in system.probes] == ["B X"]
    W = 3000 * np.pi / 30
    modes = thermal_modes(system, W, shared_heat_ratio(system, W, "displacement", 0.5))
    assert len(modes.eigenvalues) == 1


def test_readme_python_snippet_runs():
    code = re.search(r"```python\n(.*?)```", README, re.S).group(1)
    exec(compile(code, "README.md", "exec"), {})
