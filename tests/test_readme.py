"""Every command of the README's "Command line" section runs as written (on the real TUM frame in ../shared)."""

import json
import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
README = (REPO / "README.md").read_text()


def _block(after: str, lang: str) -> str:
    i = README.index(after)
    m = re.compile(rf"```{lang}\n(.*?)```", re.S).search(README, i)
    return m.group(1)


def readme_commands() -> list[list[str]]:
    """The ``geo-relight`` lines of the first ``sh`` block after "## Command line", ``$F`` expanded."""
    env, cmds = {}, []
    for line in _block("## Command line", "sh").splitlines():
        words = shlex.split(line, comments=True)
        if not words:
            continue
        if len(words) == 1 and "=" in words[0] and words[0][0].isalpha():
            k, v = words[0].split("=", 1)
            env[k] = v
            continue
        assert words[0] == "geo-relight", f"unexpected README command {line!r}"
        cmds.append([re.sub(r"\$(\w+)", lambda m: env[m.group(1)], w) for w in words[1:]])
    return cmds


def test_readme_lists_commands():
    cmds = readme_commands()
    assert {c[0] for c in cmds} >= {"decompose", "envmap", "relight", "enhance"}
    assert any("-1,0,0" in c for c in cmds)  # the negative direction that argparse once refused


def test_every_readme_command_runs(tmp_path):
    cmds = readme_commands()
    shared = REPO.parent / "shared"
    frames = {w for c in cmds for w in c if w.startswith("../shared/")}
    if not all((REPO / f).exists() for f in frames):
        pytest.skip("the README's real frames are not in ../shared")
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    # what the README says the user makes by hand: a painted map and an edits file
    (tmp_path / "edits.json").write_text(_block("### Edits JSON", "json"))
    assert json.loads((tmp_path / "edits.json").read_text())
    # the two edits files of the several --edits examples
    (tmp_path / "above.json").write_text(json.dumps([{"type": "add_light", "direction": [0, -1, 0.3],
                                                      "radius_deg": 30, "intensity": 4}]))
    (tmp_path / "warm.json").write_text(json.dumps([{"type": "add_light", "direction": [-1, 0, 0], "radius_deg": 30,
                                                     "intensity": 3, "color": [1, 0.8, 0.6]}]))
    for c in cmds:
        if (tmp_path / "env.png").is_file() and not (tmp_path / "env_painted.png").exists():
            shutil.copy(tmp_path / "env.png", tmp_path / "env_painted.png")  # "after painting on env.png"
        args = [str(shared.parent / w[3:]) if w.startswith("../shared/") else w for w in c]
        r = subprocess.run([sys.executable, "-m", "geo_relight", *args], cwd=tmp_path, env=env,
                           capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, f"geo-relight {' '.join(c)}\n{r.stderr}"
        out = Path(tmp_path, args[args.index("--out") + 1])
        assert out.exists(), f"{out} not written by geo-relight {' '.join(c)}"
