"""Installing where users install: `scripts/setup.sh` uses a .venv where python3 is
externally managed (PEP 668), `scripts/py` runs the Python that holds the install, and
the README's two commands are the ones CI runs."""
from __future__ import annotations

import importlib.util
import os
import re
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _detector():
    spec = importlib.util.spec_from_file_location("externally_managed", ROOT / "scripts" / "externally_managed.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.externally_managed


def test_detection_rule(tmp_path):
    managed = _detector()
    stdlib = tmp_path / "lib" / "python3.11"
    stdlib.mkdir(parents=True)
    assert not managed(str(stdlib), "/usr", "/usr")             # no marker: pip may install
    (stdlib / "EXTERNALLY-MANAGED").write_text("[externally-managed]\nError=use a venv\n")
    assert managed(str(stdlib), "/usr", "/usr")                 # Debian's python3
    assert not managed(str(stdlib), "/work/.venv", "/usr")      # a venv made from it


def test_detector_agrees_with_this_interpreter():
    marker = Path(sysconfig.get_path("stdlib")) / "EXTERNALLY-MANAGED"
    expected = marker.is_file() and sys.prefix == sys.base_prefix
    rc = subprocess.run([sys.executable, str(ROOT / "scripts" / "externally_managed.py")], check=False).returncode
    assert rc == (0 if expected else 1)


def _system_python_with_marker() -> str:
    for exe in ("/usr/bin/python3",):
        if not os.access(exe, os.X_OK):
            continue
        code = "import sysconfig, os; print(os.path.isfile(os.path.join(sysconfig.get_path('stdlib'), 'EXTERNALLY-MANAGED')))"
        out = subprocess.run([exe, "-c", code], capture_output=True, text=True, check=False).stdout.strip()
        if out == "True":
            return exe
    pytest.skip("no externally managed (PEP 668) system python3 here")


def test_real_pep668_python_and_a_venv_from_it(tmp_path):
    exe = _system_python_with_marker()
    script = str(ROOT / "scripts" / "externally_managed.py")
    assert subprocess.run([exe, script], check=False).returncode == 0
    subprocess.run([exe, "-m", "venv", "--without-pip", str(tmp_path / "venv")], check=True, timeout=60)
    assert subprocess.run([str(tmp_path / "venv" / "bin" / "python"), script], check=False).returncode == 1


def _fake_python(path: Path, tag: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(f'#!/bin/sh\necho "{tag} $*"\n')
    path.chmod(0o755)


def test_launcher_prefers_the_checkouts_venv(tmp_path):
    (tmp_path / "scripts").mkdir()
    shutil.copy2(ROOT / "scripts" / "py", tmp_path / "scripts" / "py")
    _fake_python(tmp_path / "bin" / "python3", "system")
    env = {**os.environ, "PATH": f"{tmp_path / 'bin'}{os.pathsep}{os.environ['PATH']}"}
    env.pop("PYTHON", None)
    def run(**kw):
        return subprocess.run([str(tmp_path / "scripts" / "py"), "-m", "sne", "--help"], capture_output=True,
                                          text=True, check=True, cwd=tmp_path, **kw).stdout.strip()
    assert run(env=env) == "system -P -m sne --help"
    _fake_python(tmp_path / "other" / "python", "chosen")
    assert run(env={**env, "PYTHON": str(tmp_path / "other" / "python")}) == "chosen -P -m sne --help"
    _fake_python(tmp_path / ".venv" / "bin" / "python", "venv")
    assert run(env=env) == "venv -P -m sne --help"
    # From another folder too: the .venv is found next to the script, not in the cwd.
    assert subprocess.run([str(tmp_path / "scripts" / "py"), "x"], capture_output=True, text=True, check=True,
                          cwd="/", env=env).stdout.strip() == "venv -P x"


def test_setup_script_uses_the_detector_and_the_venv():
    text = (ROOT / "scripts" / "setup.sh").read_text()
    assert 'if "$PY" scripts/externally_managed.py; then' in text
    assert "-m venv .venv" in text and "PY=.venv/bin/python" in text
    proc = subprocess.run(["bash", "-n", str(ROOT / "scripts" / "setup.sh")], capture_output=True, text=True,
                          check=False)
    assert proc.returncode == 0, proc.stderr


def test_readme_commands_are_what_ci_runs():
    readme = (ROOT / "README.md").read_text()
    quick = readme[readme.index("## Quick start"):readme.index("## How well")]
    commands = re.findall(r"```bash\n(.*?)\n```", quick, flags=re.DOTALL)
    assert commands == [
        "bash scripts/setup.sh && scripts/py -m sne estimate examples/steps.xyz -o steps_normals.ply",
        "bash scripts/setup.sh --test && scripts/py -m pytest -q tests",
    ]
    assert commands[1] in (ROOT / ".ci" / "run").read_text()
    # The quick start's output is not something to commit.
    assert "/steps_normals.ply" in (ROOT / ".gitignore").read_text().split()


def test_readme_usage_examples_do_not_overwrite_each_others_inputs():
    readme = (ROOT / "README.md").read_text()
    use = readme[readme.index("## Use"):]
    block = re.search(r"```bash\n(.*?)\n```", use, flags=re.DOTALL).group(1)
    inputs, outputs = set(), []
    for line in block.splitlines():
        argv = line.split("#")[0].split()
        if argv[:2] == ["sne", "estimate"]:
            inputs.add(argv[2])
            outputs.append(argv[argv.index("-o") + 1])
    assert outputs and not inputs & set(outputs)
    assert len(set(outputs)) == len(outputs)


def test_las_is_a_default_dependency():
    import tomllib

    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    deps = [re.split(r"[<>=; ]", d)[0] for d in meta["dependencies"]]
    assert "laspy" in deps and "lazrs" in deps
    # The configs are read with tomllib, which needs 3.11.
    assert meta["requires-python"] == ">=3.11"
