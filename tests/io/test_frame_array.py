"""frame_array.FrameArray answers every way the code base reads a capture's arrays as the memory map did."""
import numpy as np
import pytest

from deep4d_addon.io.frame_array import FrameArray
from deep4d_addon.core.errors import Deep4DError


@pytest.fixture
def pair(tmp_path):
    a = np.random.default_rng(0).normal(size=(7, 5, 3)).astype(np.float32)
    np.save(tmp_path / "a.npy", a)
    return FrameArray(tmp_path / "a.npy"), a


KEYS = [3, -1, np.int64(2), np.array(4), slice(None), slice(1, 4), slice(None, None, 2), slice(5, 1, -2),
        slice(10, 20), [0, 6, 2], np.array([1, 2, 3, 5]), np.array([[0, 1], [6, 6]]), [], np.arange(7) % 2 == 0,
        (slice(None), 0), (2, slice(1, 3)), (slice(1, 3), 1, 2), (Ellipsis, 0), (None,), Ellipsis, (3,)]


@pytest.mark.parametrize("key", KEYS, ids=[repr(k) for k in KEYS])
def test_indexing_matches_numpy(pair, key):
    fa, a = pair
    np.testing.assert_array_equal(fa[key], a[key])
    assert fa[key].shape == a[key].shape and fa[key].dtype == a.dtype


def test_what_an_array_answers(pair):
    fa, a = pair
    assert (fa.shape, fa.ndim, len(fa), fa.dtype, fa.size, fa.nbytes) == (a.shape, a.ndim, len(a), a.dtype, a.size,
                                                                          a.nbytes)
    np.testing.assert_array_equal(np.asarray(fa), a)
    np.testing.assert_array_equal(np.asarray(fa, dtype=np.float64), a.astype(np.float64))
    np.testing.assert_array_equal(np.concatenate([fa, fa]), np.concatenate([a, a]))
    np.testing.assert_array_equal(np.stack(list(fa)), a)
    assert np.shape(fa) == a.shape
    out = np.empty((5, 3), np.float32)
    np.testing.assert_array_equal(fa.read_into(4, out), a[4])
    for bad in (7, -8):
        with pytest.raises(IndexError):
            fa[bad]
    with pytest.raises(IndexError):
        fa[[0, 9]]
    with pytest.raises(IndexError):
        fa[np.ones(3, bool)]


def test_a_damaged_header_or_size_is_refused_at_opening(tmp_path):
    p = tmp_path / "a.npy"
    p.write_bytes(b"not an npy file at all")
    with pytest.raises(Deep4DError, match=r"a.npy: unreadable \("):
        FrameArray(p)
    np.save(p, np.zeros((2, 3), np.float32))
    with open(p, "ab") as f:
        f.write(b"\0" * 4)
    with pytest.raises(Deep4DError, match=r"a.npy: 156 bytes, its header describes 152 \(shape \(2, 3\) float32\); "
                                          r"the file is truncated or damaged$"):
        FrameArray(p)
    np.save(p, np.float32(1))
    with pytest.raises(Deep4DError, match="a single value"):
        FrameArray(p)
    np.save(p, np.asfortranarray(np.zeros((2, 3), np.float32)))
    with pytest.raises(Deep4DError, match="Fortran order"):
        FrameArray(p)
