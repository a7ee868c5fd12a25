"""rosbag2's sqlite3 storage: one of our bags converted by an independent writer (rosbags) reads the same.

The bag is test_bag_analysis's hand-made lockstep run (written by our BagWriter, every number in it
worked out by hand); rosbags converts it to sqlite3 storage (`metadata.yaml` storage_identifier
sqlite3, one `.db3` file), and `qmlp bag info`, `analyze` and `compare` must give what they give
for the MCAP original.
"""

from __future__ import annotations

import json
import shutil
import sqlite3
import subprocess
import sys

import pytest
import yaml

from qmlp_ros.bag import analysis as an
from qmlp_ros.bag import metadata as md
from qmlp_ros.bag.reader import BagError, iter_messages, read_run_metadata, read_summary
from qmlp_ros.bag.recover import recover
from tests.ros_helpers import qmlp_cmd
from tests.test_bag_analysis import write_lockstep_bag

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


def rosbags_convert(src, dst) -> None:
    """`rosbags-convert --dst-storage sqlite3`, rosbags' own command (run as `python -m rosbags.convert`)."""
    r = subprocess.run([sys.executable, "-m", "rosbags.convert", "--src", str(src), "--dst", str(dst),
                        "--dst-storage", "sqlite3"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    root = tmp_path_factory.mktemp("sqlite")
    ours = root / "ours"
    write_lockstep_bag(ours)
    sq = root / "sq"
    rosbags_convert(ours, sq)
    return ours, sq


def qmlp(*args):
    r = subprocess.run(qmlp_cmd(*args), capture_output=True, text=True, timeout=120)
    return r.returncode, r.stdout, r.stderr


def test_the_converted_bag_is_rosbag2_sqlite3(bags):
    _, sq = bags
    assert md.load(sq).storage_identifier == "sqlite3"
    (db,) = sq.glob("*.db3")
    con = sqlite3.connect(db)
    assert {"topics", "messages"} <= {r[0] for r in con.execute("SELECT name FROM sqlite_master")}
    con.close()
    assert not list(sq.glob("*.mcap"))


def test_info_reads_sqlite3_like_the_mcap_original(bags):
    ours, sq = bags
    rc, out, err = qmlp("bag", "info", str(sq))
    assert rc == 0, err
    assert "sqlite3" in out and "no summary" not in out + err
    a, b = read_summary(ours), read_summary(sq)
    assert b.storage == "sqlite3" and a.storage == "mcap"
    assert b.counts() == a.counts() == md.load(ours).counts()
    assert (b.message_count, b.start_ns, b.end_ns) == (a.message_count, a.start_ns, a.end_ns)
    assert [(t.name, t.type, t.type_hash) for t in b.topics] == [(t.name, t.type, t.type_hash) for t in a.topics]
    rc, out, err = qmlp("bag", "info", str(sq), "--json")
    d = json.loads(out)
    assert d["storage"] == "sqlite3" and {t["name"]: t["count"] for t in d["topics"]} == a.counts()
    (db,) = sq.glob("*.db3")
    assert read_summary(db).counts() == a.counts()  # a single .db3 file is a bag too


def test_messages_decode_to_the_same_values(bags):
    ours, sq = bags
    for topic in ("/qmlp/step", "/qmlp/action", "/qmlp/episode"):
        a = [(m.log_time, m.msg) for m in iter_messages(ours, topics=[topic])]
        b = [(m.log_time, m.msg) for m in iter_messages(sq, topics=[topic])]
        assert [t for t, _ in a] == [t for t, _ in b] and len(a) > 0
        for (_, x), (_, y) in zip(a, b, strict=True):
            assert repr(x) == repr(y)
    raw = next(iter_messages(sq, topics=["/qmlp/step"], decode=False))
    assert isinstance(raw.msg, bytes)


def test_analyze_gives_the_same_returns_from_both(bags):
    ours, sq = bags
    a, b = an.analyze(ours), an.analyze(sq)
    assert b.returns == a.returns and b.returns["mean"] == pytest.approx(23 / 3)
    assert [(e["episode"], e["return"], e["length"], e["end"]) for e in b.episodes] == [
        (e["episode"], e["return"], e["length"], e["end"]) for e in a.episodes]
    da, db = a.to_dict(), b.to_dict()
    # rosbags keeps no custom_data, so the run metadata (env, seed, policy) is gone; all else is equal
    for d in (da, db):
        d.pop("bag")
        d.pop("run")
    assert db == da
    rc, out, err = qmlp("bag", "compare", str(ours), str(sq), "--json")
    assert rc == 0, err
    c = json.loads(out)
    assert c["a"]["return_mean"] == c["b"]["return_mean"] == pytest.approx(23 / 3) and c["return_difference"] == 0
    rc, out, err = qmlp("bag", "analyze", str(sq))
    assert rc == 0 and "return mean 7.667" in out, out + err


def test_run_metadata_from_custom_data(bags, tmp_path):
    """A sqlite3 bag that kept metadata.yaml's custom_data (qmlp.<key>, as we write it) has our run metadata."""
    ours, sq = bags
    kept = tmp_path / "kept"
    shutil.copytree(sq, kept)
    doc = yaml.safe_load((kept / md.FILENAME).read_text())
    doc["rosbag2_bagfile_information"]["custom_data"] = md.load(ours).custom_data
    (kept / md.FILENAME).write_text(yaml.safe_dump(doc))
    assert read_run_metadata(kept) == read_run_metadata(ours) and read_run_metadata(ours)["env"] == "Test-v0"
    assert an.analyze(kept).to_dict()["run"] == an.analyze(ours).to_dict()["run"]


def test_an_older_schema_decodes_from_installed_definitions(bags, tmp_path):
    """Humble's sqlite3 files (schema 3) hold no message definitions: the installed .msg files decode them."""
    _, sq = bags
    old = tmp_path / "old"
    shutil.copytree(sq, old)
    (db,) = old.glob("*.db3")
    con = sqlite3.connect(db)
    con.execute("DROP TABLE message_definitions")
    con.execute("UPDATE schema SET schema_version = 3")
    con.commit()
    con.close()
    assert an.analyze(old).returns == an.analyze(sq).returns


def test_unknown_storage_and_non_bags_are_named(bags, tmp_path):
    _, sq = bags
    other = tmp_path / "other"
    shutil.copytree(sq, other)
    meta = (other / md.FILENAME).read_text().replace("storage_identifier: sqlite3", "storage_identifier: fancydb")
    (other / md.FILENAME).write_text(meta)
    with pytest.raises(BagError, match="storage 'fancydb'"):
        read_summary(other)
    rc, _, err = qmlp("bag", "info", str(other))
    assert rc == 2 and "'fancydb'" in err and "mcap and sqlite3" in err

    plain = tmp_path / "plain.db3"
    con = sqlite3.connect(plain)
    con.execute("CREATE TABLE t (x)")
    con.commit()
    con.close()
    with pytest.raises(BagError, match="without rosbag2's `topics` and `messages` tables"):
        read_summary(plain)
    with pytest.raises(BagError, match="recover rebuilds MCAP files only"):
        recover(sq)
