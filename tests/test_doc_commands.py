"""Every shell command of README.md and docs/*.md runs as written.

Each fenced ``bash`` block is run, in the order of the page, as one bash
script (``set -eo pipefail``, job control on) in a scratch copy of the
project, so outputs and ``cp ... docs/`` land there; its ``.venv`` is the one
this test runs in, and ``UV_NO_SYNC=1`` says the README's set-up is done
(``uv run`` leaves the environment as it is). A long command gets a
short-duration option appended (``SHORTER``: argparse keeps an option's last
value); a line that cannot run unattended is replaced by ``:`` (``SKIP``,
with the reason). The static check (every Panda command names
``--extra panda``) is not slow.
"""

import contextlib
import os
import re
import shlex
import shutil
import signal
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]

# (pattern, reason): lines that cannot run unattended here.
SKIP = [
    (r"pip install uv && uv run --locked --extra dev pytest$", "the test suite itself"),
    (r"\bpytest\b", "the test suite (CI runs it)"),
    (r"apt-get|PTSF_CHROMIUM=/path", "installs a browser / a placeholder path"),
    (r"jupyter lab", "starts a notebook server"),
    (r"^xdg-open", "opens a browser"),
    (r"tcp://scheduler", "needs a remote Dask scheduler"),
    (r" \[--", "a synopsis: [optional] arguments"),
]
# The README's set-up installs uv first; uv is there.
SETUP_PREFIX = "python -m pip install uv && "

# (pattern, options appended): long runs made short.
SHORTER = [
    (r"ptsf_drake\.run\b.*--height-study", " --dz-step 0.05"),
    (r"ptsf_drake\.run\b(?!.*--interactive)", " --sim-duration 0.3"),
    (r"ptsf_drake\.run\b.*(--meshcat|--interactive)", " --duration-limit 1"),
    (r"ptsf_drake\.examples\.teleop\b", " --duration 0.4 --move 0.3"),
    (
        r"ptsf_drake\.tools\.bench\b(?!.*(--scale|--velocity|--guard))",
        " --repeats 1 --states 20 --no-rss",
    ),
    (
        r"ptsf_drake\.tools\.bench\b.*--velocity",
        " --repeats 1 --states 5 --sizes 3x7 --families sphere",
    ),
    (r"ptsf_drake\.tools\.bench\b.*--scale", " --quick --duration 0.05"),
    (r"ptsf_drake\.tools\.sweep\b", " --scenario short.yaml"),
    (r"ptsf_drake\.tools\.sweep\b.*--random", " --random 2"),
    (r"ptsf_drake\.tools\.robustness\b", " --quick"),
    (r"ptsf_drake\.tools\.sim_arm\b", " --duration 2"),
]
# Job control on (``set -m``), as in a terminal: a background job is its
# own process group and takes Ctrl-C (``kill -INT %1``; without it bash
# starts background jobs with SIGINT ignored). At exit, the jobs a block
# left running are stopped.
HEADER = (
    "set -eo pipefail\nset -m\n"
    "trap 'for p in $(jobs -p); do kill -TERM -- -$p 2>/dev/null; done' EXIT\n"
)
# Files the pages' commands name as the user's own.
USER_FILES = {
    "short.yaml": "sim_duration_s: 0.3\n",
    "my.yaml": "filter: esf\nrho: 2.0\nsim_duration_s: 0.3\n",
}
# Runs that need the Panda's model.
PANDA = re.compile(
    r"--robot panda"
    r"|tools\.(guard|commander|sim_arm|guard_replay|bus_study|bus_latency)\b"
)


def bash_blocks(page: Path) -> list[tuple[int, list[str]]]:
    """The page's ```bash blocks: (line number, logical lines), with
    backslash continuations joined."""
    blocks, block, start = [], None, 0
    for n, line in enumerate(page.read_text().splitlines(), 1):
        if block is None:
            if line.strip() == "```bash":
                block, start = [], n + 1
        elif line.strip() == "```":
            blocks.append((start, block))
            block = None
        elif block and block[-1].endswith("\\"):
            block[-1] = block[-1][:-1].rstrip() + " " + line.strip()
        else:
            block.append(line)
    return blocks


def _split_comment(line: str) -> tuple[str, str]:
    m = re.match(r"^(.*?)(\s+#.*)?$", line)
    return m.group(1), m.group(2) or ""


def as_run(line: str) -> str:
    """The line as the test runs it: set-up prefix dropped, skipped or
    shortened."""
    command, comment = _split_comment(line.strip())
    command = command.removeprefix(SETUP_PREFIX)
    if not command or command.startswith("#"):
        return line
    for pattern, reason in SKIP:
        if re.search(pattern, line.strip()):
            return ": " + shlex.quote(f"skipped ({reason}): {command}")
    background = command.endswith("&") and not command.endswith("&&")
    if background:
        command = command[:-1].rstrip()
    for pattern, extra in SHORTER:
        if re.search(pattern, command):
            command += extra
    return command + (" &" if background else "") + comment


def _commands():
    for page in PAGES:
        for start, lines in bash_blocks(page):
            yield page, start, lines


def test_every_panda_command_names_the_panda_extra():
    missing = [
        f"{page.relative_to(ROOT)}:{start}: {line}"
        for page, start, lines in _commands()
        for line in lines
        if PANDA.search(line)
        and "uv run" in line
        and not re.search(r"--extra (panda|dev)\b", line)
    ]
    assert not missing, "\n".join(missing)


def test_the_runner_shortens_and_skips_as_listed():
    teleop = "uv run python -m ptsf_drake.examples.teleop --robot baxter   # a path"
    assert as_run(teleop) == (
        "uv run python -m ptsf_drake.examples.teleop --robot baxter"
        " --duration 0.4 --move 0.3   # a path"
    )
    guard = "uv run python -m ptsf_drake.tools.sim_arm --duration 10 &"
    assert as_run(guard).endswith("--duration 10 --duration 2 &")
    assert as_run("sudo apt-get install chromium").startswith(": 'skipped (")
    assert as_run(SETUP_PREFIX + "uv run --locked --extra dev pytest").startswith(
        ": 'skipped (the test suite itself)"
    )
    # The skip line is one quoted word for bash, whatever the reason holds.
    skipped = as_run("uv run --extra dev pytest -m 'slow or not slow'")
    assert subprocess.run(["bash", "-n", "-c", skipped]).returncode == 0
    assert as_run(SETUP_PREFIX + "uv run x").startswith("uv run x")
    assert [n for n, _ in bash_blocks(ROOT / "README.md")]  # it found blocks


@pytest.fixture(scope="module")
def scratch(tmp_path_factory):
    """A copy of the project (tracked files and the working tree's edits),
    with this test's .venv."""
    root = tmp_path_factory.mktemp("project")
    files = subprocess.run(
        ["git", "ls-files", "--cached", "--others", "--exclude-standard"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
    ).stdout.split()
    for name in files:
        if (ROOT / name).is_file():
            (root / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / name, root / name)
    (root / ".venv").symlink_to(ROOT / ".venv")
    for name, text in USER_FILES.items():
        (root / name).write_text(text)
    return root


@pytest.mark.slow  # every command of the pages (several minutes)
@pytest.mark.parametrize("page", PAGES, ids=[p.name for p in PAGES])
def test_every_command_of_the_page_runs_as_written(page, scratch):
    env = dict(os.environ, UV_NO_SYNC="1", MPLBACKEND="Agg")
    env.pop("CI", None)
    for start, lines in bash_blocks(page):
        script = HEADER + "\n".join(as_run(x) for x in lines) + "\n"
        process = subprocess.Popen(
            ["bash", "-c", script],
            cwd=scratch,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            start_new_session=True,
        )
        try:
            out, _ = process.communicate(timeout=600)
        finally:  # background commands the block left running
            with contextlib.suppress(ProcessLookupError):
                os.killpg(process.pid, signal.SIGTERM)
        assert process.returncode == 0, (
            f"{page.name}:{start}: the block exited with {process.returncode}\n"
            f"{script}\n--- output (last 3000 characters) ---\n{out[-3000:]}"
        )
