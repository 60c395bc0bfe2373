"""Every code block of README.md runs, in order, as a reader would paste it.

Python blocks run in one namespace, one after another (a later block may use what an earlier one
made); bash blocks run line by line, ``&&`` chains split, ``warpshadow ...`` through the CLI's
``main`` in the same process (exit status 0 required). All of it runs in a scratch folder where
``usd_scenes``, ``examples`` and ``bench`` are links into the checkout, so outputs (``out/``,
``tiles/``) land there. ``NAME=$(python -c "...")`` runs the Python and sets ``$NAME`` for the lines
after it. Three kinds of command are not run here, and the test says which:

- installing (``python3 -m venv``, ``. .venv/bin/activate``, ``pip install``): CI installs before
  it tests, which is that command run;
- ``python -m pytest``: this suite;
- benchmark scripts (``python bench/...``): minutes each; :func:`test_readme_benchmark_commands`
  runs them when ``WARPSHADOW_README_BENCH=1`` (marked slow).
"""

import os
import pathlib
import re
import shlex
import string
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
_FENCE = re.compile(r"^```(\w*)\n(.*?)^```", re.S | re.M)
_ASSIGN = re.compile(r'^(?P<name>[A-Za-z_]\w*)=\$\(python -c "(?P<code>[^"]*)"\)$')
SETUP = ("python3 -m venv", ". .venv/bin/activate", "pip install")
SUITE = ("python -m pytest",)
BENCH = ("python bench/",)


def blocks() -> list[tuple[str, str, int]]:
    """``(language, text, line)`` of every fenced block, in order."""
    text = README.read_text()
    return [(m[1], m[2], text.count("\n", 0, m.start()) + 1) for m in _FENCE.finditer(text)]


def commands(text: str) -> list[str]:
    """The commands of a bash block: one per line, ``&&`` chains split, comments dropped."""
    out = []
    for line in text.splitlines():
        line = line.split(" #")[0].strip()
        if line and not line.startswith("#"):
            out += [c.strip() for c in line.split("&&") if c.strip()]
    return out


def _kind(command: str) -> str:
    for kind, starts in (("setup", SETUP), ("suite", SUITE), ("bench", BENCH)):
        if command.startswith(starts):
            return kind
    if command.startswith("warpshadow "):
        return "cli"
    if _ASSIGN.match(command):
        return "assign"
    raise AssertionError(f"README command this test does not know how to run: {command!r}")


@pytest.fixture
def scratch(tmp_path, monkeypatch):
    for name in ("usd_scenes", "examples", "bench"):
        (tmp_path / name).symlink_to(ROOT / name, target_is_directory=True)
    monkeypatch.chdir(tmp_path)
    return tmp_path


def test_readme_has_python_and_bash_blocks():
    langs = [lang for lang, _, _ in blocks()]
    assert langs.count("python") >= 5 and langs.count("bash") >= 3
    assert set(langs) <= {"python", "bash", ""}, set(langs)


def test_readme_blocks_run_in_order(scratch, capsys):
    pytest.importorskip("pxr")
    pytest.importorskip("OpenEXR")
    from warpshadow import cli

    namespace: dict = {"__name__": "__readme__"}
    variables: dict = {}
    not_run = {"setup": 0, "suite": 0, "bench": 0}
    for lang, text, line in blocks():
        if lang == "python":
            try:
                exec(compile(text, f"README.md:{line}", "exec"), namespace)
            except Exception as exc:  # say which block, keep the traceback
                raise AssertionError(f"README.md block at line {line} failed: {exc!r}") from exc
        elif lang == "bash":
            for command in commands(text):
                kind = _kind(command)
                command = string.Template(command).safe_substitute(variables)
                if kind == "assign":
                    m = _ASSIGN.match(command)
                    proc = subprocess.run([sys.executable, "-c", m["code"]], capture_output=True, text=True)
                    assert proc.returncode == 0, f"README.md:{line}: {command!r}: {proc.stderr}"
                    variables[m["name"]] = proc.stdout.strip()
                elif kind == "cli":
                    try:
                        rc = cli.main(shlex.split(command)[1:])
                    except SystemExit as exc:  # argparse ends --help this way
                        rc = exc.code or 0
                    err = capsys.readouterr().err
                    assert rc == 0, f"README.md:{line}: {command!r} exited {rc}: {err}"
                else:
                    not_run[kind] += 1
    assert not_run["setup"] >= 1 and not_run["suite"] == 1  # what the docstring says is left out, and no more
    assert (scratch / "out").is_dir()


@pytest.mark.slow
@pytest.mark.skipif(os.environ.get("WARPSHADOW_README_BENCH") != "1", reason="minutes: WARPSHADOW_README_BENCH=1")
def test_readme_benchmark_commands(scratch):
    for lang, text, line in blocks():
        for command in commands(text) if lang == "bash" else []:
            if _kind(command) == "bench":
                argv = shlex.split(command)
                proc = subprocess.run([sys.executable, *argv[1:]], cwd=ROOT, capture_output=True, text=True)
                assert proc.returncode == 0, f"README.md:{line}: {command!r}: {proc.stderr[-2000:]}"
