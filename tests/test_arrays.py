"""imgmesh.arrays against the numpy functions it replaces."""
from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from imgmesh.arrays import unique

_DTYPES = st.sampled_from([np.int8, np.int32, np.int64, np.uint8, np.uint32, np.bool_, np.float64])


@settings(max_examples=200, deadline=None)
@given(_DTYPES.flatmap(lambda dt: hnp.arrays(dt, hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=7))))
def test_unique_is_numpys(values):
    got, want = unique(values), np.unique(values)
    assert got.dtype == want.dtype and got.shape == want.shape
    np.testing.assert_array_equal(got, want)


def test_unique_of_lists_and_large_id_arrays():
    np.testing.assert_array_equal(unique([3, 1, 3, 2]), [1, 2, 3])
    rng = np.random.default_rng(0)
    ids = rng.integers(0, 10**7, 200_000)
    np.testing.assert_array_equal(unique(ids.reshape(-1, 4)), np.unique(ids))
