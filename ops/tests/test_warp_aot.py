"""ops.warp_aot's packing: the cache entries as <= piece_mb pieces of one tar.gz, named as the
device machine's Warp cache (root/.cache/warp/<version>/<entry>), old pieces replaced."""

import io
import os
import tarfile

from ops import warp_aot


def test_pack_splits_one_archive_named_as_the_device_cache(tmp_path):
  cache = tmp_path / "kernels" / "1.18.0"
  entries = []
  for name in ("mod_a_0123abc", "mod_b_4567def"):
    (cache / name).mkdir(parents=True)
    (cache / name / "kernel.cubin").write_bytes(os.urandom(1_500_000))  # incompressible
    entries.append(str(cache / name))
  out = tmp_path / "warpcache"
  out.mkdir()
  (out / "cache.tgz.9").write_bytes(b"stale")  # a piece of an earlier, larger pack
  (out / "gpucache.tgz.0").write_bytes(b"other")  # savecache's pieces are left alone
  paths = warp_aot.pack(entries, str(out), piece_mb=1)
  assert len(paths) == 3  # 3 MB of gzip in 1 MiB pieces
  assert [p.rsplit("/", 1)[1] for p in paths] == [f"cache.tgz.{i}" for i in range(len(paths))]
  assert sorted(p.name for p in out.iterdir()) == sorted(
    [f"cache.tgz.{i}" for i in range(len(paths))] + ["gpucache.tgz.0"]
  )
  data = b"".join(open(p, "rb").read() for p in paths)
  assert all(len(open(p, "rb").read()) <= 1 << 20 for p in paths)
  with tarfile.open(fileobj=io.BytesIO(data), mode="r:gz") as tar:
    names = sorted(m.name for m in tar.getmembers() if m.isfile())
  assert names == [
    f"root/.cache/warp/1.18.0/{n}/kernel.cubin" for n in ("mod_a_0123abc", "mod_b_4567def")
  ]
