"""The public API: every exported name resolves, is documented, and the
version is the CHANGELOG's; importing the package does not load Drake."""

import re
import subprocess
import sys
from pathlib import Path

import ptsf_drake as ptsf

ROOT = Path(__file__).resolve().parent.parent


def test_every_exported_name_resolves_and_has_a_docstring():
    for name in ptsf.__all__:
        value = getattr(ptsf, name)
        if name != "__version__":
            assert (value.__doc__ or "").strip(), f"{name} has no docstring"
    assert sorted(set(ptsf.__all__)) == sorted(ptsf.__all__)


def test_version_is_the_changelogs_newest():
    newest = re.search(
        r"^## (\d+\.\d+\.\d+)", (ROOT / "CHANGELOG.md").read_text(), re.M
    )
    assert newest and newest.group(1) == ptsf.__version__


def test_package_xml_has_the_same_version():
    text = (ROOT / "models" / "package.xml").read_text()
    assert re.search(r"<version>(.*?)</version>", text).group(1) == ptsf.__version__


def test_importing_the_package_does_not_load_drake():
    code = "import sys, ptsf_drake, ptsf_drake.errors; print('pydrake' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.stdout.strip() == "False", out.stderr


def test_no_exported_name_is_also_a_submodule():
    # Importing ptsf_drake.X sets the package attribute X to the module, which
    # then hides a lazily exported function of the same name (it happened to
    # ptsf.safety_summary once ptsf_drake.safety_summary had been imported).
    import pkgutil

    modules = {m.name for m in pkgutil.iter_modules(ptsf.__path__)}
    assert not modules & set(ptsf.__all__), sorted(modules & set(ptsf.__all__))
