"""The config store: numbered versions, diff, rollback, and no torn files when killed."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from core.config import ConfigError, load_config, parse_config
from core.config_store import ConfigStore, StoreError

CONFIGS = Path(__file__).resolve().parents[2] / "configs"


def test_save_list_get_diff_rollback(tmp_path: Path) -> None:
    store = ConfigStore(tmp_path)
    base = load_config(CONFIGS / "escooter.yaml")
    v1 = store.save(base, author="alice", source="test")
    changed = base.model_copy(update={"name": "tuned"})
    v2 = store.save(changed, author="bob", source="editor")
    assert (v1.version, v2.version) == (1, 2)
    assert [v.author for v in store.versions()] == ["alice", "bob"]
    assert store.get(2).name == "tuned"
    assert [c.path for c in store.diff(1, 2)] == ["name"]
    v3 = store.rollback(1, author="carol")
    assert v3.version == 3 and "rollback" in v3.source
    latest = store.latest()
    assert latest is not None and latest[0] == 3 and latest[1] == base
    with pytest.raises(StoreError):
        store.get(99)


def test_invalid_document_changes_nothing(tmp_path: Path) -> None:
    store = ConfigStore(tmp_path)
    store.save(load_config(CONFIGS / "escooter.yaml"), author="a", source="t")
    before = sorted(p.name for p in tmp_path.iterdir())
    with pytest.raises(ConfigError):
        store.save_document({"name": "x"}, author="a", source="t")
    assert sorted(p.name for p in tmp_path.iterdir()) == before


WRITER = """
import sys
from core.config import load_config
from core.config_store import ConfigStore
store = ConfigStore(sys.argv[1])
base = load_config(sys.argv[2])
i = 0
print("ready", flush=True)
while True:
    i += 1
    store.save(base.model_copy(update={"name": f"save {i}"}), author="writer", source="kill test")
"""


def test_killed_writer_never_leaves_a_torn_version(tmp_path: Path) -> None:
    store_dir = tmp_path / "store"
    env = {**os.environ, "PYTHONPATH": str(CONFIGS.parent)}
    for kills in range(12):
        proc = subprocess.Popen(
            [sys.executable, "-c", WRITER, str(store_dir), str(CONFIGS / "escooter.yaml")],
            stdout=subprocess.PIPE, env=env,
        )
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == b"ready"
        time.sleep(0.05 + 0.01 * kills)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    store = ConfigStore(store_dir)
    versions = store.versions()
    assert len(versions) > 12  # the writers did save between kills
    numbers = [v.version for v in versions]
    assert numbers == list(range(1, len(numbers) + 1))
    for v in numbers:  # every version on disk is whole and valid
        config = store.get(v)
        assert config.name.startswith("save ")
        assert parse_config(store.document(v)) == config
