"""The docs site builds with `mkdocs build --strict` (broken links, anchors and API references fail);
the README's test command is .ci/run's; the rl-zoo3 outputs are ignored by git."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def test_mkdocs_build_strict(tmp_path):
    for module in ("mkdocs", "material", "mkdocstrings", "mkdocstrings_handlers.python"):
        pytest.importorskip(module)
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    res = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-q", "-d", str(tmp_path / "site")],
                         cwd=ROOT, capture_output=True, text=True, env=env, timeout=600, check=False)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    site = tmp_path / "site"
    for page in ("index.html", "env/index.html", "experts/index.html", "training/index.html",
                 "datasets/index.html", "comparison/index.html", "results/index.html",
                 "reproducibility/index.html", "clients/index.html", "api/index.html"):
        assert (site / page).is_file(), page
    api = (site / "api" / "index.html").read_text()
    assert "train.datasets.write_dataset" in api and "ImplicitFixedTimeExpert" in api  # generated from docstrings


def test_the_readme_test_command_is_ci():
    readme = (ROOT / "README.md").read_text()
    ci = (ROOT / ".ci" / "run").read_text().strip().splitlines()[-1]
    assert f"```bash\n{ci}\n```" in readme
    assert '".[all,clients,docs]"' in ci


@pytest.mark.skipif(shutil.which("git") is None or not (ROOT / ".git").exists(), reason="needs the git checkout")
@pytest.mark.parametrize("path", ["logs/ppo/ChainedTracking-v0_1/x.zip", "videos/x.mp4", "runs/compare/x/results.json"])
def test_tool_outputs_are_ignored_by_git(path):
    res = subprocess.run(["git", "check-ignore", "-q", path], cwd=ROOT, check=False)
    assert res.returncode == 0, f"{path} is not ignored"
