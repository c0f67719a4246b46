"""The kernels' cache directory follows every kernel source (estimator/kernel_cache.py)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numba

from estimator import kernel_cache
from estimator.kernel_cache import ROOT, sources_digest


def _tree(tmp: Path) -> Path:
    for pkg in kernel_cache.PACKAGES:
        (tmp / pkg).mkdir()
    (tmp / "estimator" / "a_kernel.py").write_text("@njit(cache=True)\ndef f(x): return x\n")
    (tmp / "replay" / "b_kernel.py").write_text("@njit(cache=True)\ndef g(x): return f(x)\n")
    (tmp / "krang_hw" / "plain.py").write_text("def h(): return 1\n")
    return tmp


def test_the_digest_changes_with_any_kernel_source_and_only_with_them(tmp_path: Path) -> None:
    root = _tree(tmp_path)
    d0 = sources_digest(root)
    assert len(d0) == 16 and d0 == sources_digest(root)
    (root / "krang_hw" / "plain.py").write_text("def h(): return 2\n")  # no kernel in it
    assert sources_digest(root) == d0
    # the callee changed, the caller's file did not: numba alone would keep the caller's
    (root / "estimator" / "a_kernel.py").write_text("@njit(cache=True)\ndef f(x): return -x\n")
    d1 = sources_digest(root)
    assert d1 != d0
    (root / "replay" / "b_kernel.py").rename(root / "replay" / "c_kernel.py")
    assert sources_digest(root) != d1  # the path counts too


def test_numba_caches_in_this_versions_directory() -> None:
    d = kernel_cache.cache_dir()
    if os.environ.get("NUMBA_CACHE_DIR"):
        assert d is None
        return
    assert d is not None and d.name == sources_digest() and d.is_dir()
    assert str(d) == numba.config.CACHE_DIR
    assert [p for p in d.parent.iterdir() if p.is_dir()] == [d]  # older versions removed


def test_an_edited_kernel_source_gets_a_new_directory_and_the_old_goes(tmp_path: Path) -> None:
    """A copy of the project's kernel modules in a scratch root: import the cache module
    there, edit a callee kernel, import again (a new process each time)."""
    root = tmp_path / "proj"
    for pkg in kernel_cache.PACKAGES:
        for p in (ROOT / pkg).rglob("*.py"):
            q = root / p.relative_to(ROOT)
            q.parent.mkdir(parents=True, exist_ok=True)
            q.write_bytes(p.read_bytes())
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    code = "import estimator.kernel_cache as k; print(k.cache_dir())"

    def where() -> Path:
        out = subprocess.run([sys.executable, "-c", code], cwd=root, env=env, check=True,
                             capture_output=True, text=True).stdout.strip()
        return Path(out)

    first = where()
    assert first.parent == root / ".numba-cache" and first.is_dir()
    callee = root / "estimator" / "kane_kernel.py"
    callee.write_text(callee.read_text() + "\n# edited\n")
    second = where()
    assert second != first and second.is_dir() and not first.exists()
