import os

import pytest

from vidman.io import atomic_dir, load_safetensors, read_json


def _write(path, text):
    with atomic_dir(path) as tmp:
        (tmp / "weights").write_text(text)


def test_atomic_dir_keeps_a_complete_directory_through_a_kill_between_its_renames(tmp_path, monkeypatch):
    model = tmp_path / "model"
    _write(model, "old")
    real = os.replace

    def killed_before_the_new_one_moves_in(src, dst):
        if str(src).endswith(".tmp"):
            raise KeyboardInterrupt("killed")  # the old directory is already out of the way
        return real(src, dst)

    monkeypatch.setattr(os, "replace", killed_before_the_new_one_moves_in)
    with pytest.raises(KeyboardInterrupt):
        _write(model, "new")
    monkeypatch.setattr(os, "replace", real)
    kept = [d for d in (model, tmp_path / "model.old") if (d / "weights").exists()]
    assert [(d / "weights").read_text() for d in kept] == ["old"]  # the old model survives, complete
    _write(model, "newer")  # the next write puts things right
    assert (model / "weights").read_text() == "newer"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model"]


def test_file_readers_name_the_file(tmp_path):
    bad = tmp_path / "x.safetensors"
    bad.write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{not json")
    with pytest.raises(ValueError, match=f"{bad}: not a readable safetensors file"):
        load_safetensors(bad)
    with pytest.raises(FileNotFoundError, match="no such weights file"):
        load_safetensors(tmp_path / "none.safetensors")
    (tmp_path / "s.json").write_text("{")
    with pytest.raises(ValueError, match="s.json: cannot read JSON"):
        read_json(tmp_path / "s.json")


def test_concurrent_save_json_writers_never_lose_the_file(tmp_path):
    """Threads writing one JSON file each rename their own complete temporary file (they shared one
    temporary name before, and a writer could find it renamed away by another)."""
    import json
    import threading

    from vidman.io import save_json

    path = tmp_path / "memo.json"
    errors = []

    def write(i):
        try:
            for k in range(50):
                save_json(path, {"writer": i, "k": k})
        except Exception as e:  # noqa: BLE001 - the test reports any failure
            errors.append(e)

    threads = [threading.Thread(target=write, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == [] and json.loads(path.read_text())["k"] == 49
    assert not list(tmp_path.glob("*.tmp"))


def test_atomic_write_keeps_the_old_file_when_the_writer_crashes_mid_write(tmp_path):
    from vidman.io import atomic_file, atomic_write_text

    path = tmp_path / "eval.json"
    atomic_write_text(path, "old")

    def crashing_writer(tmp):
        tmp.write_text("half of the ne")  # part of the new file is on disk when the writer dies
        raise RuntimeError("killed mid-write")

    with pytest.raises(RuntimeError, match="killed mid-write"):
        with atomic_file(path) as tmp:
            crashing_writer(tmp)
    assert path.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["eval.json"]  # the partial file is removed
    atomic_write_text(path, "new", fsync=True)
    assert path.read_text() == "new"


def test_atomic_file_names_a_temporary_file_per_process_and_thread(tmp_path):
    """Two threads writing one file at once write to two temporary files, and the last rename wins."""
    import threading

    from vidman.io import atomic_file

    names, both_inside = [], threading.Barrier(2)

    def write(i):
        with atomic_file(tmp_path / "x.bin") as tmp:
            tmp.write_bytes(str(i).encode())
            names.append(tmp.name)
            both_inside.wait(timeout=10)  # neither has renamed yet: their temporary files coexist

    threads = [threading.Thread(target=write, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(set(names)) == 2 and all(n.startswith(f"x.bin.{os.getpid()}.") for n in names)
    assert (tmp_path / "x.bin").read_bytes() in (b"0", b"1")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.bin"]
