"""The TF tree against an independent reference: scipy's Rotation and Slerp (tests only)."""

from __future__ import annotations

import re

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pytest
from scipy.spatial.transform import Rotation, Slerp

from ingest import tf as tfmod
from ingest.errors import (
    DynamicChainError,
    FrameConflictError,
    FrameCycleError,
    FrameNotConnectedError,
    IngestError,
)
from ingest.schema import TRANSFORMS
from ingest.tf import LinkKind, TfTree

T0 = 1_765_000_000_000_000_000
XYZ_TOL = 1e-9  # mm
Q_TOL = 1e-12


def quats(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def rows(
    parent: str,
    child: str,
    t: np.ndarray,
    xyz: np.ndarray,
    q: np.ndarray,
    topic: str = "/tf",
) -> pa.Table:
    t = np.asarray(t, np.int64)
    xyz = np.broadcast_to(np.asarray(xyz, float), (len(t), 3))
    q = np.broadcast_to(np.asarray(q, float), (len(t), 4))
    cols = {
        "log_time_ns": t,
        "stamp_ns": t,
        "parent_frame": [parent] * len(t),
        "child_frame": [child] * len(t),
        "x_mm": xyz[:, 0],
        "y_mm": xyz[:, 1],
        "z_mm": xyz[:, 2],
        "qw": q[:, 0],
        "qx": q[:, 1],
        "qy": q[:, 2],
        "qz": q[:, 3],
        "topic": [topic] * len(t),
    }
    return pa.table(cols, schema=TRANSFORMS)


class Ref:
    """One link evaluated with numpy interp + scipy Slerp, times relative to T0."""

    def __init__(self, t: np.ndarray, xyz: np.ndarray, q: np.ndarray) -> None:
        self.t = (np.asarray(t, np.int64) - T0).astype(float)
        self.xyz = np.broadcast_to(np.asarray(xyz, float), (len(t), 3))
        self.rot = Rotation.from_quat(np.broadcast_to(q, (len(t), 4)), scalar_first=True)

    def at(self, tq: np.ndarray) -> tuple[np.ndarray, Rotation]:
        if len(self.t) == 1:
            n = len(tq)
            return np.repeat(self.xyz, n, axis=0), Rotation.concatenate([self.rot] * n)
        tr = (np.asarray(tq, np.int64) - T0).astype(float)
        xyz = np.column_stack([np.interp(tr, self.t, self.xyz[:, k]) for k in range(3)])
        return xyz, Slerp(self.t, self.rot)(tr)


def compose(a: tuple[np.ndarray, Rotation], b: tuple[np.ndarray, Rotation]):
    return a[0] + a[1].apply(b[0]), a[1] * b[1]


def invert(a: tuple[np.ndarray, Rotation]):
    r = a[1].inv()
    return -r.apply(a[0]), r


def assert_pose(xyz: np.ndarray, quat: np.ndarray, ref: tuple[np.ndarray, Rotation]) -> None:
    np.testing.assert_allclose(xyz, ref[0], rtol=0, atol=XYZ_TOL)
    q_ref = ref[1].as_quat(scalar_first=True).reshape(-1, 4)
    # q and −q are the same rotation: compare with the sign that matches.
    sign = np.where(np.sum(quat * q_ref, axis=1) < 0, -1.0, 1.0)[:, None]
    np.testing.assert_allclose(quat, q_ref * sign, rtol=0, atol=Q_TOL)
    np.testing.assert_allclose(np.linalg.norm(quat, axis=1), 1.0, rtol=0, atol=Q_TOL)


def moving(rng: np.random.Generator, n: int, t_start: int, dt: int, jitter: bool = True):
    t = T0 + t_start + np.arange(n, dtype=np.int64) * dt
    if jitter:
        t = t + rng.integers(0, dt // 3, n)
    return t, rng.uniform(-500, 500, (n, 3)), quats(rng, n)


def test_two_moving_links_and_static_tool() -> None:
    rng = np.random.default_rng(1)
    l1 = moving(rng, 200, 0, 4_000_000)
    l2 = moving(rng, 150, 20_000_000, 6_000_000)
    tool = (np.array([T0]), rng.uniform(-50, 50, 3), quats(rng, 1)[0])
    table = pa.concat_tables(
        [
            rows("base", "link1", *l1),
            rows("link1", "link2", *l2),
            rows("link2", "tool0", *tool, topic="/tf_static"),
        ]
    )
    tree = TfTree.from_table(table)
    chain = tree.chain("base", "tool0")
    assert [(s.parent, s.child, s.inverted) for s in chain.steps] == [
        ("base", "link1", False),
        ("link1", "link2", False),
        ("link2", "tool0", False),
    ]
    assert chain.nearest_dynamic is not None and chain.nearest_dynamic.child == "link2"

    lo, hi = max(l1[0][0], l2[0][0]), min(l1[0][-1], l2[0][-1])
    t = np.sort(rng.integers(lo, hi + 1, 5000))
    got = tree.lookup("base", "tool0", t)
    assert got.valid.all()
    r1, r2, rt = Ref(*l1), Ref(*l2), Ref(*tool)
    ref = compose(compose(r1.at(t), r2.at(t)), rt.at(t))
    assert_pose(got.xyz_mm, got.quat_wxyz, ref)

    # TCP samples: the log_times of link2 (nearest dynamic link to tool0), where link1
    # also has data; the rest give no sample.
    times = tree.sample_times("base", "tool0")
    np.testing.assert_array_equal(times, l2[0])
    s = tree.samples("base", "tool0")
    inside = (l2[0] >= l1[0][0]) & (l2[0] <= l1[0][-1])
    assert 0 < inside.sum() < len(inside)
    np.testing.assert_array_equal(s.t_ns, l2[0][inside])
    ref = compose(compose(r1.at(s.t_ns), r2.at(s.t_ns)), rt.at(s.t_ns))
    assert_pose(s.xyz_mm, s.quat_wxyz, ref)
    # At its own sample times the nearest link is its recorded sample, not interpolated.
    own = Ref(l2[0][inside], l2[1][inside], l2[2][inside])
    assert_pose(
        s.xyz_mm, s.quat_wxyz, compose(compose(r1.at(s.t_ns), own.at(s.t_ns)), rt.at(s.t_ns))
    )


def test_chain_through_a_sibling_branch_and_upwards() -> None:
    rng = np.random.default_rng(2)
    odom = moving(rng, 100, 0, 10_000_000)
    base = moving(rng, 300, 0, 3_333_333)
    fix = (np.array([T0 + 5]), rng.uniform(-900, 900, 3), quats(rng, 1)[0])
    cam = (np.array([T0 + 7]), rng.uniform(-900, 900, 3), quats(rng, 1)[0])
    tree = TfTree.from_table(
        pa.concat_tables(
            [
                rows("map", "odom", *odom),
                rows("odom", "base_link", *base),
                rows("map", "fixture_1", *fix, topic="/tf_static"),
                rows("fixture_1", "camera", *cam, topic="/tf_static"),
            ]
        )
    )
    chain = tree.chain("base_link", "camera")
    assert chain.ancestor == "map"
    assert [(s.parent, s.child, s.inverted) for s in chain.steps] == [
        ("odom", "base_link", True),
        ("map", "odom", True),
        ("map", "fixture_1", False),
        ("fixture_1", "camera", False),
    ]
    lo, hi = max(odom[0][0], base[0][0]), min(odom[0][-1], base[0][-1])
    t = np.sort(rng.integers(lo, hi + 1, 3000))
    got = tree.lookup("base_link", "camera", t)
    assert got.valid.all()
    ro, rb, rf, rc = Ref(*odom), Ref(*base), Ref(*fix), Ref(*cam)
    ref = compose(invert(compose(ro.at(t), rb.at(t))), compose(rf.at(t), rc.at(t)))
    assert_pose(got.xyz_mm, got.quat_wxyz, ref)

    # Target above world: base_link → map is the inverse of map → base_link.
    up = tree.lookup("base_link", "map", t)
    assert_pose(up.xyz_mm, up.quat_wxyz, invert(compose(ro.at(t), rb.at(t))))
    # Up through the static links, across, and down: the inverse of the first lookup.
    back = tree.lookup("camera", "base_link", t)
    assert_pose(back.xyz_mm, back.quat_wxyz, invert(ref))
    # Samples of an upward chain are at the nearest dynamic link: odom → base_link.
    np.testing.assert_array_equal(tree.sample_times("base_link", "map"), odom[0])
    # world == target is the identity, valid everywhere, with no sample times.
    same = tree.lookup("odom", "odom", t[:5])
    assert same.valid.all()
    np.testing.assert_array_equal(same.quat_wxyz, np.tile([1.0, 0, 0, 0], (5, 1)))
    assert len(tree.sample_times("odom", "odom")) == 0


def test_several_dynamic_links_across_chunks() -> None:
    rng = np.random.default_rng(3)
    links = [moving(rng, 400, k * 1_000_000, 2_500_000) for k in range(5)]
    names = ["world", "a", "b", "c", "d", "tcp"]
    tree = TfTree.from_table(
        pa.concat_tables([rows(names[k], names[k + 1], *links[k]) for k in range(5)])
    )
    lo = max(lk[0][0] for lk in links)
    hi = min(lk[0][-1] for lk in links)
    t = rng.integers(lo, hi + 1, 3 * tfmod._CHUNK + 17)  # unsorted, several chunks
    got = tree.lookup("world", "tcp", t)
    refs = [Ref(*lk) for lk in links]
    ref = refs[0].at(t)
    for r in refs[1:]:
        ref = compose(ref, r.at(t))
    assert got.valid.all()
    assert_pose(got.xyz_mm, got.quat_wxyz, ref)
    # The reverse chain is the inverse pose.
    back = tree.lookup("tcp", "world", t)
    assert_pose(back.xyz_mm, back.quat_wxyz, invert(ref))


def test_links_published_together_are_read_at_their_own_samples() -> None:
    """Two moving links of the same messages (robot_state_publisher's chain): looked up at
    a stretch of their own sample times, across chunks, each link is its recorded sample;
    lookup_columns is the same poses as component rows."""
    rng = np.random.default_rng(11)
    n = 3 * tfmod._CHUNK + 50
    t = T0 + np.arange(n, dtype=np.int64) * 4_000_000 + rng.integers(0, 1_000_000, n)
    a, b = (
        (rng.uniform(-500, 500, (n, 3)), quats(rng, n)),
        (rng.uniform(-50, 50, (n, 3)), quats(rng, n)),
    )
    table = pa.concat_tables([rows("base", "a", t, *a), rows("a", "b", t, *b)])
    tree = TfTree.from_table(table)
    for sel in (slice(None), slice(7, n - 5), slice(tfmod._CHUNK + 3, 2 * tfmod._CHUNK + 9)):
        ts = t[sel]
        got = tree.lookup("base", "b", ts)
        assert got.valid.all()
        ref = compose(
            Ref(t[sel], a[0][sel], a[1][sel]).at(ts), Ref(t[sel], b[0][sel], b[1][sel]).at(ts)
        )
        assert_pose(got.xyz_mm, got.quat_wxyz, ref)
        cols = tree.lookup_columns("base", "b", ts)
        np.testing.assert_array_equal(cols.v, np.vstack([got.xyz_mm.T, got.quat_wxyz.T]))
        # the inverse chain walks the same links upwards
        back = tree.lookup("b", "base", ts)
        assert_pose(back.xyz_mm, back.quat_wxyz, invert(ref))
    # a query time between samples still interpolates, and one outside is masked
    mid = (t[:-1] + t[1:]) // 2
    got = tree.lookup("base", "b", np.concatenate([mid, [t[-1] + 1]]))
    assert got.valid[:-1].all() and not got.valid[-1]
    ref = compose(Ref(t, *a).at(mid), Ref(t, *b).at(mid))
    assert_pose(got.xyz_mm[:-1], got.quat_wxyz[:-1], ref)


def test_midpoints_match_scipy_slerp_and_sign_flips_take_the_short_arc() -> None:
    rng = np.random.default_rng(4)
    t, xyz, q = moving(rng, 500, 0, 4_000_000, jitter=False)
    # Neighbours up to 150° apart, then every other sample sent as −q.
    q = np.vstack([q[:1], q[1:]])
    flipped = q * np.where(np.arange(len(q)) % 2, -1.0, 1.0)[:, None]
    mid = (t[:-1] + t[1:]) // 2
    frac = t[:-1] + (t[1:] - t[:-1]) // 7
    tq = np.concatenate([mid, frac])
    ref = Ref(t, xyz, q).at(tq)
    for qs in (q, flipped):
        tree = TfTree.from_table(rows("a", "b", t, xyz, qs))
        got = tree.lookup("a", "b", tq)
        assert got.valid.all()
        assert_pose(got.xyz_mm, got.quat_wxyz, ref)
    # The midpoint of a 90° turn about z is 45°, not the 270° long way round.
    q90 = np.array([[1.0, 0, 0, 0], [-np.sqrt(0.5), 0, 0, -np.sqrt(0.5)]])
    tree = TfTree.from_table(rows("a", "b", np.array([T0, T0 + 2]), np.zeros(3), q90))
    got = tree.lookup("a", "b", np.array([T0 + 1]))
    angle = 2 * np.arccos(abs(got.quat_wxyz[0, 0]))
    assert abs(angle - np.pi / 4) < 1e-12
    # Equal neighbours (θ = 0) give that rotation, not 0/0.
    same = np.tile(q[:1], (2, 1))
    tree = TfTree.from_table(rows("a", "b", np.array([T0, T0 + 4]), np.zeros(3), same))
    np.testing.assert_allclose(
        tree.lookup("a", "b", np.array([T0 + 1])).quat_wxyz, same[:1], rtol=0, atol=Q_TOL
    )
    # Tiny rotations between samples (below the slerp fallback threshold) stay exact.
    dq = Rotation.from_rotvec([[0, 0, 0], [1e-11, 2e-11, 0]])
    tiny = dq.as_quat(scalar_first=True)
    tree = TfTree.from_table(rows("a", "b", np.array([T0, T0 + 4]), np.zeros(3), tiny))
    got = tree.lookup("a", "b", np.array([T0 + 1]))
    assert_pose(
        got.xyz_mm,
        got.quat_wxyz,
        Ref(np.array([T0, T0 + 4]), np.zeros(3), tiny).at(np.array([T0 + 1])),
    )


def test_times_outside_a_dynamic_link_are_masked_not_extrapolated() -> None:
    rng = np.random.default_rng(5)
    l1 = moving(rng, 50, 0, 4_000_000)
    l2 = moving(rng, 50, 100_000_000, 4_000_000)
    tree = TfTree.from_table(pa.concat_tables([rows("w", "a", *l1), rows("a", "t", *l2)]))
    t = np.array(
        [l1[0][0] - 1, l1[0][0], l2[0][0] - 1, l2[0][0], l1[0][-1], l1[0][-1] + 1, l2[0][-1]]
    )
    got = tree.lookup("w", "t", t)
    np.testing.assert_array_equal(got.valid, [False, False, False, True, True, False, False])
    assert np.isnan(got.xyz_mm[~got.valid]).all() and np.isnan(got.quat_wxyz[~got.valid]).all()
    assert np.isfinite(got.xyz_mm[got.valid]).all()
    # Endpoints of a single link are valid and equal the recorded samples.
    one = tree.lookup("w", "a", l1[0][[0, -1]])
    assert one.valid.all()
    np.testing.assert_array_equal(one.xyz_mm, l1[1][[0, -1]])


def test_unrelated_trees_and_the_not_connected_message() -> None:
    rng = np.random.default_rng(6)
    q = quats(rng, 1)[0]
    tree = TfTree.from_table(
        pa.concat_tables(
            [
                rows("map", "odom", np.array([T0, T0 + 10]), [1.0, 0, 0], q),
                rows("odom", "base_link", np.array([T0, T0 + 10]), [0, 1.0, 0], q),
                rows("base_link", "arm", np.array([T0]), [0, 0, 1.0], q),
                rows("arm", "hand", np.array([T0]), [0, 0, 1.0], q),
                rows("hand", "tool0", np.array([T0]), [0, 0, 1.0], q),
                rows("world", "fixture_1", np.array([T0]), [5.0, 0, 0], q, "/tf_static"),
            ]
        )
    )
    assert tree.trees() == [
        tfmod.Tree("map", ("map", "odom", "base_link", "arm", "hand", "tool0")),
        tfmod.Tree("world", ("world", "fixture_1")),
    ]
    with pytest.raises(FrameNotConnectedError) as err:
        tree.chain("world", "tool0")
    msg = str(err.value)
    assert "'tool0'" in msg and "world frame 'world'" in msg
    assert "trees found: map → {odom, base_link, arm, hand, …}; world → {fixture_1}" in msg
    assert isinstance(err.value, IngestError)
    with pytest.raises(FrameNotConnectedError, match=r"frame 'nope' \(the target frame\) is not"):
        tree.lookup("world", "nope", np.array([T0]))
    with pytest.raises(FrameNotConnectedError, match=r"frame 'base' \(the world frame\).*map →"):
        tree.samples("base", "tool0")
    empty = TfTree.from_table(TRANSFORMS.empty_table())
    with pytest.raises(FrameNotConnectedError, match="no transforms"):
        empty.chain("world", "tool0")
    assert empty.frames == () and empty.links == () and empty.trees() == []


def test_a_link_published_once_is_static_and_holds_at_every_time() -> None:
    rng = np.random.default_rng(7)
    dyn = moving(rng, 20, 0, 4_000_000)
    once = (np.array([T0 + 999_000_000_000]), rng.uniform(-9, 9, 3), quats(rng, 1)[0])
    twice = (np.array([T0, T0 + 4]), rng.uniform(-9, 9, (2, 3)), quats(rng, 2))
    tree = TfTree.from_table(
        pa.concat_tables([rows("w", "a", *dyn), rows("a", "t", *once), rows("w", "b", *twice)])
    )
    kinds = {(lk.parent, lk.child): lk for lk in tree.links}
    assert kinds["a", "t"].kind is LinkKind.STATIC and kinds["a", "t"].rate_hz is None
    assert kinds["w", "b"].kind is LinkKind.DYNAMIC
    assert kinds["w", "a"].kind is LinkKind.DYNAMIC
    assert kinds["w", "a"].rate_hz == pytest.approx(19e9 / (dyn[0][-1] - dyn[0][0]))
    # The once-published link was stamped long after `dyn` ends, yet holds at all times.
    got = tree.lookup("w", "t", dyn[0])
    assert got.valid.all()
    assert_pose(got.xyz_mm, got.quat_wxyz, compose(Ref(*dyn).at(dyn[0]), Ref(*once).at(dyn[0])))
    # All-static chain: one constant pose, one sample time (when the chain is known).
    pose = tree.static_pose("a", "t")
    np.testing.assert_allclose(pose.xyz_mm, once[1], rtol=0, atol=XYZ_TOL)
    np.testing.assert_array_equal(tree.sample_times("a", "t"), once[0])
    s = tree.samples("a", "t")
    assert len(s.t_ns) == 1 and np.array_equal(s.xyz_mm[0], pose.xyz_mm)
    assert tree.lookup("a", "t", np.array([0, T0, 2**62])).valid.all()
    with pytest.raises(DynamicChainError, match="dynamic link w → a"):
        tree.static_pose("w", "t")


def test_tf_static_topic_is_static_and_keeps_the_newest() -> None:
    rng = np.random.default_rng(8)
    t = np.array([T0 + 30, T0 + 10, T0 + 20])  # out of order on purpose
    xyz, q = rng.uniform(-9, 9, (3, 3)), quats(rng, 3)
    tree = TfTree.from_table(
        pa.concat_tables(
            [
                rows("w", "fixture_1", t, xyz, q, topic="/cell/tf_static"),
                rows("w", "cam", t, xyz, q, topic="/tf"),
            ]
        )
    )
    links = {lk.child: lk for lk in tree.links}
    assert links["fixture_1"].kind is LinkKind.STATIC
    assert links["fixture_1"].published == 3 and links["fixture_1"].samples == 1
    assert links["cam"].kind is LinkKind.DYNAMIC
    pose = tree.static_pose("w", "fixture_1")
    np.testing.assert_allclose(pose.xyz_mm, xyz[0], rtol=0, atol=XYZ_TOL)  # log_time T0+30
    assert_pose(
        pose.xyz_mm[None],
        pose.quat_wxyz[None],
        (xyz[:1], Rotation.from_quat(q[:1], scalar_first=True)),
    )


def test_a_frame_with_two_parents_is_a_conflict() -> None:
    q = np.array([1.0, 0, 0, 0])
    tree = TfTree.from_table(
        pa.concat_tables(
            [
                rows("base", "tool0", np.array([T0, T0 + 5]), [1.0, 0, 0], q),
                rows("flange", "tool0", np.array([T0]), [2.0, 0, 0], q),
                rows("tool0", "probe", np.array([T0]), [3.0, 0, 0], q),
                rows("base", "fixture_1", np.array([T0]), [4.0, 0, 0], q),
            ]
        )
    )
    assert tree.conflicts == {"tool0": (("base", 2), ("flange", 1))}
    with pytest.raises(
        FrameConflictError, match=r"frame 'tool0' has 2 parents.*'base' \(2 samples\), 'flange'"
    ):
        tree.lookup("base", "probe", np.array([T0]))
    # Frames that do not walk through the conflicted one still resolve.
    np.testing.assert_array_equal(tree.static_pose("base", "fixture_1").xyz_mm, [4.0, 0, 0])
    assert any(tr.root == "tool0" for tr in tree.trees())


def test_repeated_times_unsorted_rows_dictionary_columns_and_many_links() -> None:
    rng = np.random.default_rng(9)
    t, xyz, q = moving(rng, 60, 0, 4_000_000)
    dup_t = np.concatenate([t, t[[10, 20]]])
    dup_xyz = np.vstack([xyz, xyz[[10, 20]] + 100.0])  # later duplicates: tf2 keeps the first
    dup_q = np.vstack([q, q[[10, 20]]])
    # Rows out of time order; the duplicates come later in the log than the originals.
    order = np.concatenate([rng.permutation(len(t)), [len(t), len(t) + 1]])
    table = rows("w", "a", dup_t[order], dup_xyz[order], dup_q[order])
    # 40 unrelated static links exercise the argsort grouping path.
    extra = [rows(f"f{k}", f"g{k}", np.array([T0]), [k, 0, 0], [1.0, 0, 0, 0]) for k in range(40)]
    big = pa.concat_tables([table, *extra])
    dict_cols = big.set_column(
        big.schema.get_field_index("child_frame"),
        "child_frame",
        big.column("child_frame").dictionary_encode(),
    )
    for tb in (big, dict_cols):
        tree = TfTree.from_table(tb)
        link = next(lk for lk in tree.links if lk.child == "a")
        assert (link.samples, link.published, link.repeated) == (60, 62, 2)
        got = tree.lookup("w", "a", t)
        np.testing.assert_array_equal(got.xyz_mm, xyz)
        assert tree.static_pose("f7", "g7").xyz_mm.tolist() == [7.0, 0, 0]
        assert len(tree.links) == 41
        assert len(tree.trees()) == 41


def test_bad_rows_are_rejected_and_quaternions_normalised() -> None:
    t = np.array([T0, T0 + 10, T0 + 20])
    q = np.array([[2.0, 0, 0, 0], [0.0, 0, 0, 0], [0, 0, 0, 3.0]])
    tree = TfTree.from_table(rows("w", "a", t, np.zeros(3), q))
    (link,) = tree.links
    assert (link.samples, link.rejected) == (2, 1)
    got = tree.lookup("w", "a", np.array([T0, T0 + 10, T0 + 20]))
    np.testing.assert_allclose(got.quat_wxyz[[0, 2]], [[1, 0, 0, 0], [0, 0, 0, 1]], atol=0)
    assert got.valid.all()  # T0+10 interpolates between the two kept samples


def test_cycles_and_bad_inputs_raise() -> None:
    q = np.array([1.0, 0, 0, 0])
    tree = TfTree.from_table(
        pa.concat_tables(
            [
                rows("a", "b", np.array([T0]), [1.0, 0, 0], q),
                rows("b", "c", np.array([T0]), [1.0, 0, 0], q),
                rows("c", "a", np.array([T0]), [1.0, 0, 0], q),
                rows("root", "x", np.array([T0]), [1.0, 0, 0], q),
            ]
        )
    )
    with pytest.raises(FrameCycleError, match=re.escape("cycle: b → c → a → b")):
        tree.chain("root", "b")
    assert {tr.root for tr in tree.trees()} >= {"root"}
    with pytest.raises(ValueError, match="1-D integer"):
        tree.lookup("root", "x", np.array([1.5]))
    with pytest.raises(ValueError, match="lacks column"):
        TfTree.from_table(pa.table({"log_time_ns": [1]}))


def test_tail_carries_a_stretch_of_the_log_into_the_next() -> None:
    """The tail before a cut, plus the rows after it, looks up what the whole log does."""
    rng = np.random.default_rng(3)
    n = 200
    t = np.arange(n, dtype=np.int64) * 4_000_000
    rows = []
    for i in range(n):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        rows.append(("base", "arm", int(t[i]), rng.normal(size=3) * 100, q, "/tf"))
        if i % 50 == 0:  # a slow link: once in the first stretch, later again
            rows.append(("map", "odom", int(t[i]), rng.normal(size=3), [1.0, 0, 0, 0], "/tf"))
    rows.append(("arm", "tool", 0, [0.0, 0.0, 100.0], [1.0, 0, 0, 0], "/tf_static"))
    table = pa.table(
        {
            "log_time_ns": [r[2] for r in rows],
            "stamp_ns": [r[2] for r in rows],
            "parent_frame": [r[0] for r in rows],
            "child_frame": [r[1] for r in rows],
            "x_mm": [float(r[3][0]) for r in rows],
            "y_mm": [float(r[3][1]) for r in rows],
            "z_mm": [float(r[3][2]) for r in rows],
            "qw": [float(r[4][0]) for r in rows],
            "qx": [float(r[4][1]) for r in rows],
            "qy": [float(r[4][2]) for r in rows],
            "qz": [float(r[4][3]) for r in rows],
            "topic": [r[5] for r in rows],
        },
        schema=TRANSFORMS,
    )
    cut = int(t[30])
    whole = TfTree.from_table(table)
    first = TfTree.from_table(table.filter(pc.less(table.column("log_time_ns"), cut)))
    rest = table.filter(pc.greater_equal(table.column("log_time_ns"), cut))
    second = TfTree.from_table(pa.concat_tables([first.tail(cut), rest]))
    q = t[(t >= t[29]) & (t < t[-1])] + 1_000_000
    a, b = whole.lookup("base", "tool", q), second.lookup("base", "tool", q)
    assert a.valid.all() and b.valid.all()
    np.testing.assert_allclose(b.xyz_mm, a.xyz_mm, atol=1e-9)
    np.testing.assert_allclose(b.quat_wxyz, a.quat_wxyz, atol=1e-12)
    kinds = {(lk.parent, lk.child): lk.kind for lk in second.links}
    assert kinds[("map", "odom")] is LinkKind.DYNAMIC  # seen once before the cut only
    assert kinds[("arm", "tool")] is LinkKind.STATIC


def test_from_parts_is_from_table_of_the_same_rows_and_carries_its_tail() -> None:
    rng = np.random.default_rng(21)
    l1 = moving(rng, 300, 0, 4_000_000)
    l2 = moving(rng, 200, 3_000_000, 6_000_000)
    tool = (np.array([T0]), rng.uniform(-50, 50, 3), quats(rng, 1)[0])
    table = pa.concat_tables(
        [
            rows("base", "a", *l1),
            rows("a", "b", *l2),
            rows("b", "tool0", *tool, topic="/tf_static"),
        ]
    )

    def part(parent: str, child: str, link: tuple, k: slice, static: bool = False):
        t, xyz, q = link
        v = np.vstack(
            [np.broadcast_to(xyz, (len(t), 3))[k].T, np.broadcast_to(q, (len(t), 4))[k].T]
        )
        return tfmod.LinkRows(parent, child, np.asarray(t)[k], np.ascontiguousarray(v), static)

    parts = [
        part("base", "a", l1, slice(0, 120)),
        part("a", "b", l2, slice(None)),
        part("base", "a", l1, slice(120, None)),
    ]
    whole = TfTree.from_table(table)
    mixed = TfTree.from_parts(parts, rows("b", "tool0", *tool, topic="/tf_static"))
    assert mixed.links == whole.links
    ts = tree_times = whole.sample_times("base", "tool0")
    a, b = whole.lookup("base", "tool0", ts), mixed.lookup("base", "tool0", tree_times)
    np.testing.assert_array_equal(a.valid, b.valid)
    np.testing.assert_array_equal(a.xyz_mm[a.valid], b.xyz_mm[b.valid])
    np.testing.assert_array_equal(a.quat_wxyz[a.valid], b.quat_wxyz[b.valid])
    # tail_parts says what tail says
    cut = int(l2[0][100])
    via_table = TfTree.from_table(whole.tail(cut))
    via_parts = TfTree.from_parts(whole.tail_parts(cut))
    assert via_table.links == via_parts.links
    assert {lk.kind for lk in via_parts.links} == {LinkKind.STATIC}


@pytest.mark.parametrize("inverted", [False, True])
def test_a_last_use_lookup_writes_over_its_own_link_and_gives_the_same_rows(
    inverted: bool,
) -> None:
    """lookup_columns(last_use=True) composes into the samples of the link read at its
    own times (no fresh array), bit for bit what the plain lookup gives; the tail taken
    before is not touched; an interpolated link's samples are never written."""
    rng = np.random.default_rng(8)
    arm = moving(rng, 900, 0, 4_000_000)
    base = moving(rng, 400, -1_000_000, 9_000_000)  # interpolated at the arm's times
    tool = (np.array([T0]), rng.uniform(-50, 50, 3), quats(rng, 1)[0])
    table = pa.concat_tables(
        [
            rows("world", "base", *base),
            rows("base", "flange", *arm),
            rows("flange", "tool0", *tool, topic="/tf_static"),
        ]
    )
    world, target = ("tool0", "world") if inverted else ("world", "tool0")
    plain, used = TfTree.from_table(table), TfTree.from_table(table)
    t = plain.sample_times(world, target)
    want = plain.lookup_columns(world, target, t)
    cut = int(t[t.size // 2])
    tail = used.tail_parts(cut)
    tail_before = [(p.log_time.copy(), p.v.copy()) for p in tail]
    near = used.chain(world, target).nearest_dynamic
    assert near is not None
    own = (near.parent, near.child)
    other = ("world", "base") if own == ("base", "flange") else ("base", "flange")
    other_before = used._data[other].v.copy()
    got = used.lookup_columns(world, target, t, last_use=True)
    np.testing.assert_array_equal(got.valid, want.valid)
    np.testing.assert_array_equal(got.v, want.v)
    # the base link's samples do not cover all the arm's (NaN rows written too)
    assert want.valid.all() == inverted
    assert np.shares_memory(got.v, used._data[own].v)  # written over its own samples
    np.testing.assert_array_equal(used._data[other].v, other_before)
    for p, (lt, v) in zip(tail, tail_before, strict=True):
        np.testing.assert_array_equal(p.log_time, lt)
        np.testing.assert_array_equal(p.v, v)


@pytest.mark.parametrize(
    ("world", "target"),
    [
        ("world", "tool0"),
        ("tool0", "world"),
        ("cam", "tool0"),
        ("tool0", "cam"),
        ("base", "flange"),
    ],
)
def test_the_compiled_composition_is_the_numpy_one_bit_for_bit(
    world: str, target: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Dynamic links read at their own samples (published together), statics folded on
    either side, chains walked up and down: the compiled loop gives the numpy rows bit
    for bit, written over a link's samples too (last_use)."""
    from ingest import cdr_tf_kernel

    run = cdr_tf_kernel.compose_kernel()
    assert run is not None
    calls: list[int] = []

    def spy(*args: object) -> None:
        calls.append(1)
        run(*args)  # type: ignore[arg-type]

    monkeypatch.setattr(cdr_tf_kernel, "compose_kernel_soon", lambda: spy)
    rng = np.random.default_rng(4)
    arm = moving(rng, 700, 0, 4_000_000)
    t = arm[0]
    base = (t, rng.uniform(-500, 500, (t.size, 3)), quats(rng, t.size))
    static = [
        rows(
            "flange",
            "tool0",
            np.array([T0]),
            rng.uniform(-50, 50, 3),
            quats(rng, 1)[0],
            topic="/tf_static",
        ),
        rows(
            "world",
            "cell",
            np.array([T0]),
            rng.uniform(-50, 50, 3),
            quats(rng, 1)[0],
            topic="/tf_static",
        ),
        rows(
            "cell",
            "cam",
            np.array([T0]),
            rng.uniform(-50, 50, 3),
            quats(rng, 1)[0],
            topic="/tf_static",
        ),
    ]
    table = pa.concat_tables([rows("world", "base", *base), rows("base", "flange", *arm), *static])
    plain, fast, used = (TfTree.from_table(table) for _ in range(3))
    ts = plain.sample_times(world, target)
    want = plain.lookup_columns(world, target, ts)
    got = fast.lookup_columns(world, target, ts, compiled=True)
    assert calls == [1]
    assert want.valid.all() and got.valid.all()
    np.testing.assert_array_equal(got.v, want.v)
    over = used.lookup_columns(world, target, ts, compiled=True, last_use=True)
    np.testing.assert_array_equal(over.v, want.v)
