"""The compiled kernels' disk cache (models/compiled.py): kept and found again, stale
when a function a kernel calls changed, shared by processes compiling at once, and
left out (with a warning) when no folder is writable."""
import os
import subprocess
import sys
import textwrap
import warnings

import numpy as np
import pytest

HELPER = "from thermocal.models.compiled import jit\n\n\n@jit\ndef h(x):\n    return x + {add}\n"
KERNEL = textwrap.dedent("""\
    import json, sys
    sys.path.insert(0, sys.argv[1])
    import numpy as np
    from thermocal.models.compiled import jit
    from helper import h

    @jit
    def k(a):
        s = 0.0
        for v in a:
            s += h(v)
        return s

    got = [k(np.arange(3.0)), k(np.arange(3))]          # two signatures
    print(json.dumps({"sums": got, "hits": sum(k.stats.cache_hits.values()),
                      "misses": sum(k.stats.cache_misses.values())}))
    """)


def _run(folder, cache, n=1):
    """``n`` processes run the kernel at once on one cache folder; their outputs."""
    import json

    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache)}
    procs = [subprocess.Popen([sys.executable, str(folder / "kernel.py"), str(folder)], env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(n)]
    outs = []
    for p in procs:
        out, err = p.communicate(timeout=300)
        assert p.returncode == 0, err[-3000:]
        outs.append(json.loads(out.strip().splitlines()[-1]))
    return outs


def test_cache_is_found_again_and_stale_when_a_called_helper_changes(tmp_path):
    (tmp_path / "helper.py").write_text(HELPER.format(add="1.0"))
    (tmp_path / "kernel.py").write_text(KERNEL)
    cache = tmp_path / "cache"
    first, = _run(tmp_path, cache)
    assert first["sums"] == [6.0, 6.0] and first["hits"] == 0 and first["misses"] == 2
    again, = _run(tmp_path, cache)
    assert again["sums"] == [6.0, 6.0] and again["hits"] == 2 and again["misses"] == 0
    (tmp_path / "helper.py").write_text(HELPER.format(add="2.0"))   # only the helper changes
    changed, = _run(tmp_path, cache)
    assert changed["sums"] == [9.0, 9.0], "the kernel kept the helper's old machine code"
    assert changed["hits"] == 0


def test_processes_compiling_at_once_share_one_cache(tmp_path):
    (tmp_path / "helper.py").write_text(HELPER.format(add="1.0"))
    (tmp_path / "kernel.py").write_text(KERNEL)
    cache = tmp_path / "cache"
    for out in _run(tmp_path, cache, n=3):       # cold cache: each compiles, all right
        assert out["sums"] == [6.0, 6.0]
    after, = _run(tmp_path, cache)               # then both signatures load, right
    assert after["sums"] == [6.0, 6.0] and after["hits"] == 2 and after["misses"] == 0


def _twice(a):
    s = 0.0
    for v in a:
        s += 2.0 * v
    return s


def test_no_writable_cache_folder_warns_and_still_compiles(monkeypatch):
    import numba
    from numba.core import caching

    from thermocal.models.compiled import jit

    def read_only(self):
        raise PermissionError(13, "Read-only file system", self.get_cache_path())
    from thermocal.models import compiled

    monkeypatch.setattr(compiled, "_uncached", [])
    monkeypatch.setattr(numba.config, "CACHE_DIR", "")
    monkeypatch.setattr(caching._CacheLocator, "ensure_cache_path", read_only)
    with pytest.warns(RuntimeWarning, match="not cached on disk.*NUMBA_CACHE_DIR") as said:
        kernel = jit(_twice)
        jit(_twice)                              # a second kernel: no second warning
    assert len(said) == 1
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert kernel(np.arange(4.0)) == 12.0
    assert kernel.stats.cache_path is None                # compiled in memory only


def test_called_files_hashed_once_per_process_until_changed(tmp_path, monkeypatch):
    import hashlib

    from thermocal.models import compiled

    def sha(text):
        return hashlib.sha256(text.encode()).hexdigest()

    f = tmp_path / "helper.py"
    f.write_text("a = 1\n")
    monkeypatch.setattr(compiled, "_hashes", {})
    assert compiled._file_hash(str(f)) == sha("a = 1\n")
    assert str(f) not in compiled._hashes       # just written: hashed again at each call
    f.write_text("a = 2\n")                     # the same size, perhaps the same times
    assert compiled._file_hash(str(f)) == sha("a = 2\n")
    monkeypatch.setattr(compiled, "_SETTLED_NS", -10 ** 12)     # every file settled
    assert compiled._file_hash(str(f)) == sha("a = 2\n")
    key, _ = compiled._hashes[str(f)]
    compiled._hashes[str(f)] = (key, "kept")
    assert compiled._file_hash(str(f)) == "kept"                # not read again
    f.write_text("a = 33\n")                                    # changed: read again
    assert compiled._file_hash(str(f)) == sha("a = 33\n")
