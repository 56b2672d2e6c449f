"""The symbolic shape check and the point-pair batching rule (closed cases)."""

from __future__ import annotations

import pytest
import torch

from torchcranio._checks import check_point_pair, check_shape
from torchcranio.errors import NonFiniteError, ParameterError, ShapeError


# -- check_shape ---------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("shape", "pattern", "bound"),
    [
        ((2, 5, 3), ["B", "N", "3"], {"B": 2, "N": 5}),
        ((2, 5, 3), ["B", "N", 3], {"B": 2, "N": 5}),
        ((4, 4), ["N", "N"], {"N": 4}),
        ((3, 3), (None, 3), {}),
        ((7, 2, 3, 3), ["*", 3, 3], {}),
        ((3, 3), ["*", 3, 3], {}),  # "*" matches no dimension too
        ((6, 2, 9), ["...", "K"], {"K": 9}),
        ((6, 2, 9), ["B", "...", "K"], {"B": 6, "K": 9}),
        ((), [], {}),
        ((0, 3), ["N", "3"], {"N": 0}),
    ],
)
def test_matching_shapes_bind_their_symbols(shape, pattern, bound):
    assert check_shape(torch.zeros(shape), "x", pattern) == bound


@pytest.mark.parametrize(
    ("shape", "pattern", "message"),
    [
        ((2, 5), ["B", "N", "3"], r"expected shape \(B, N, 3\), got \(2, 5\) \(2 dimensions\)"),
        ((2, 5, 4), ["B", "N", "3"], r"dimension 2 must be 3, got 4"),
        ((3, 4), ["N", "N"], r"N is 3 at dimension 0 but 4 at dimension 1"),
        ((3,), ["*", 3, 3], r"got \(3,\) \(1 dimension\)"),
        ((2, 3), ["*", 3, 3], r"dimension 0 must be 3, got 2"),
        ((2, 3, 4), (None, 3, 3), r"expected shape \(\*, 3, 3\), got \(2, 3, 4\)"),
    ],
)
def test_a_mismatch_names_the_tensor_pattern_shape_and_culprit(shape, pattern, message):
    with pytest.raises(ShapeError, match=message) as err:
        check_shape(torch.zeros(shape), "points", pattern)
    assert str(err.value).startswith("points: ")


def test_the_kornia_call_form_takes_the_name_by_keyword():
    assert check_shape(torch.zeros(2, 3), ["B", "3"], name="landmarks") == {"B": 2}
    with pytest.raises(ShapeError, match="^landmarks: "):
        check_shape(torch.zeros(2, 4), ["B", "3"], name="landmarks")
    with pytest.raises(ShapeError, match="^x: "):
        check_shape(torch.zeros(2, 4), ["B", "3"])


def test_shared_dims_tie_symbols_across_tensors():
    dims: dict[str, int] = {}
    check_shape(torch.zeros(2, 5, 3), "template", ["B", "N", "3"], dims=dims)
    check_shape(torch.zeros(2, 7, 3), "scan", ["B", "M", "3"], dims=dims)
    assert dims == {"B": 2, "N": 5, "M": 7}
    with pytest.raises(
        ShapeError, match=r"scan: .*B = 2 .*got \(3, 7, 3\) \(B = 3 at dimension 0\)"
    ):
        check_shape(torch.zeros(3, 7, 3), "scan", ["B", "M", "3"], dims=dims)
    # A failed check binds nothing: the half-matched "K" is not added.
    other = {**dims, "B": 3}
    with pytest.raises(ShapeError, match="B = 3"):
        check_shape(torch.zeros(4, 2), "other", ["K", "B"], dims=other)
    assert "K" not in other


def test_a_failed_check_leaves_the_bindings_as_they_were():
    dims = {"B": 2}
    with pytest.raises(ShapeError):
        check_shape(torch.zeros(5, 3), "w", ["N", "B"], dims=dims)
    assert dims == {"B": 2}


def test_numpy_arrays_and_non_tensors():
    np = pytest.importorskip("numpy")
    assert check_shape(np.zeros((4, 2)), "x", ["N", 2]) == {"N": 4}
    with pytest.raises(ShapeError, match="got list"):
        check_shape([1, 2], "x", ["N"])


@pytest.mark.parametrize(
    "pattern", [["*", "..."], ["B", 1.5], ["B", "not a symbol"], [True], "BN3"]
)
def test_malformed_patterns_are_parameter_errors(pattern):
    with pytest.raises(ParameterError):
        check_shape(torch.zeros(2, 3), "x", pattern)


def test_the_name_form_needs_a_pattern():
    with pytest.raises(ParameterError):
        check_shape(torch.zeros(2), "x")


# -- check_point_pair ----------------------------------------------------------------------------
def test_an_unbatched_set_is_shared_by_the_other_batch():
    a, b, batched = check_point_pair(torch.zeros(5, 3), torch.ones(4, 7, 3), ("a", "b"))
    assert a.shape == (4, 5, 3) and b.shape == (4, 7, 3) and batched
    b2, a2, batched = check_point_pair(torch.ones(4, 7, 3), torch.zeros(5, 3), ("b", "a"))
    assert (b2.shape, a2.shape, batched) == ((4, 7, 3), (4, 5, 3), True)
    assert torch.equal(a[3], torch.zeros(5, 3))


def test_two_unbatched_sets_come_back_as_a_batch_of_one():
    a, b, batched = check_point_pair([[0, 0], [1, 1]], [[2, 2]], ("a", "b"))
    assert a.shape == (1, 2, 2) and b.shape == (1, 1, 2) and not batched
    assert a.dtype == torch.get_default_dtype()


def test_a_batch_of_one_broadcasts_like_an_unbatched_set():
    a, b, batched = check_point_pair(torch.zeros(1, 5, 3), torch.ones(3, 7, 3), ("a", "b"))
    assert a.shape == (3, 5, 3) and batched


def test_different_batches_and_dimensions_are_shape_errors():
    with pytest.raises(ShapeError, match=r"a and b: batch sizes differ, got \(2, 5, 3\) and"):
        check_point_pair(torch.zeros(2, 5, 3), torch.zeros(3, 7, 3), ("a", "b"))
    with pytest.raises(ShapeError, match="a and b: dimensions differ"):
        check_point_pair(torch.zeros(5, 3), torch.zeros(7, 2), ("a", "b"))
    with pytest.raises(ShapeError, match="b: expected the last dimension D in"):
        check_point_pair(torch.zeros(5, 3), torch.zeros(7, 4), ("a", "b"), dims=(3,))
    with pytest.raises(NonFiniteError, match="b:"):
        check_point_pair(torch.zeros(5, 3), torch.full((7, 3), float("nan")), ("a", "b"))


def test_image_and_model_points_may_differ_in_dimension():
    x, X, batched = check_point_pair(
        torch.zeros(6, 2), torch.zeros(2, 6, 3), ("image", "model"), dims=(2,), dims_b=(3,)
    )
    assert x.shape == (2, 6, 2) and X.shape == (2, 6, 3) and batched


def test_dtypes_promote_or_follow_the_first_set():
    a32, b64 = torch.zeros(5, 3), torch.zeros(7, 3, dtype=torch.float64)
    a, b, _ = check_point_pair(a32, b64, ("a", "b"))
    assert a.dtype == b.dtype == torch.float64
    a, b, _ = check_point_pair(a32, b64, ("a", "b"), promote=False)
    assert a.dtype == b.dtype == torch.float32
    a, b, _ = check_point_pair(a32, b64, ("a", "b"), dtype=torch.float64)
    assert a.dtype == b.dtype == torch.float64


def test_without_expand_the_batches_come_back_as_checked():
    a, b, batched = check_point_pair(
        torch.zeros(5, 3), torch.ones(4, 7, 3), ("a", "b"), expand=False
    )
    assert a.shape == (1, 5, 3) and b.shape == (4, 7, 3) and batched


@pytest.mark.parametrize(
    ("shape", "bound"), [((5, 3), {"N": 5}), ((2, 5, 3), {"B": 2, "N": 5}), ((0, 3), {"N": 0})]
)
def test_an_optional_leading_symbol_reads_unbatched_or_batched(shape, bound):
    assert check_shape(torch.zeros(shape), "points", ["B?", "N", 3]) == bound


@pytest.mark.parametrize(
    ("shape", "message"),
    [
        ((3,), r"expected shape \(N, 3\) or \(B, N, 3\), got \(3,\) \(1 dimension\)"),
        ((1, 2, 5, 3), r"got \(1, 2, 5, 3\) \(4 dimensions\)"),
        ((5, 4), r"got \(5, 4\) \(dimension 1 must be 3, got 4\)"),
    ],
)
def test_an_optional_leading_symbol_still_bounds_the_rank(shape, message):
    with pytest.raises(ShapeError, match=message):
        check_shape(torch.zeros(shape), "points", ["B?", "N", 3])


def test_optional_symbols_share_bindings_when_present():
    dims = check_shape(torch.zeros(4, 2), "coeffs", ["B?", "k"])
    assert dims == {"B": 4, "k": 2}
    with pytest.raises(ShapeError, match="B = 4"):
        check_shape(torch.zeros(3, 7), "weights", ["B?", "n"], dims=dims)
    assert check_shape(torch.zeros(7), "weights", ["B?", "n"], dims=dims)["n"] == 7


@pytest.mark.parametrize("pattern", [["B?", "*", 3], ["N", "B?"], ["3?", "N"]])
def test_optional_symbols_lead_and_do_not_mix_with_wildcards(pattern):
    with pytest.raises(ParameterError):
        check_shape(torch.zeros(2, 3), "x", pattern)


def test_a_boolean_entry_is_rejected_even_after_its_integer_twin_was_cached():
    assert check_shape(torch.zeros(1), "x", [1]) == {}
    with pytest.raises(ParameterError):
        check_shape(torch.zeros(1), "x", [True])
