"""Fixed-token and fast-forward counts on hand-built trajectories."""
import numpy as np
import torch

from bench.execution.metrics import action_l1, agreement, correct_prefix, decode_metrics, fast_forward, fixed_tokens
from decoders import DecodeResult


def traj(*rows):
    return np.array([rows])


def test_plain_left_to_right_has_no_fixed_or_fast_forward():
    # final 1 2 3 4; one more leading token per pass
    t = traj([1, 9, 9, 9], [1, 2, 8, 8], [1, 2, 3, 7], [1, 2, 3, 4], [1, 2, 3, 4])
    assert fixed_tokens(t, [4]).tolist() == [0]
    assert fast_forward(t, [4]).tolist() == [0]
    assert correct_prefix(t, [4])[0].tolist() == [1, 2, 3, 4, 4]


def test_fixed_token_reached_while_earlier_wrong_and_kept():
    # position 3 reaches 4 at pass 1 while position 1 is wrong, and keeps it -> fixed; then a jump of 3 at pass 2
    t = traj([1, 9, 9, 9], [1, 7, 3, 4], [1, 2, 3, 4], [1, 2, 3, 4])
    assert fixed_tokens(t, [3]).tolist() == [2]          # positions 2 and 3
    assert fast_forward(t, [3]).tolist() == [2]          # prefix 1 -> 1 -> 4: the second pass gains 3 = 1 + 2


def test_token_that_is_lost_again_is_not_fixed():
    # position 3 is right at pass 1, lost at pass 2, right again at pass 3 (reached only when all before are right)
    t = traj([1, 9, 9, 9], [1, 7, 8, 4], [1, 2, 8, 5], [1, 2, 3, 4], [1, 2, 3, 4])
    assert fixed_tokens(t, [4]).tolist() == [0]


def test_initial_guess_does_not_count_as_reaching():
    t = traj([1, 9, 9, 4], [1, 2, 3, 4], [1, 2, 3, 4])
    assert fixed_tokens(t, [2]).tolist() == [0]          # at pass 1 nothing before position 3 is wrong
    t = traj([1, 9, 9, 4], [1, 8, 9, 4], [1, 2, 9, 4], [1, 2, 3, 4], [1, 2, 3, 4])
    assert fixed_tokens(t, [4]).tolist() == [1]          # kept from pass 1 while 1 and 2 are wrong


def test_passes_limit_rows_per_element():
    # element 1 stopped after 1 pass; its repeated rows must not matter
    t = np.array([[[1, 9], [1, 2], [1, 2]], [[1, 5], [1, 5], [1, 5]]])
    assert fixed_tokens(t, [2, 1]).tolist() == [0, 0]
    assert fast_forward(t, [2, 1]).tolist() == [0, 0]


def test_decode_metrics_without_trajectory_is_zero():
    r = DecodeResult(torch.zeros(2, 4, dtype=torch.long), torch.tensor([3, 3]))
    m = decode_metrics(r)
    assert m["iterations"].tolist() == [3, 3] and m["fixed_tokens"].tolist() == [0, 0]


def test_agreement_and_l1():
    assert agreement([[1, 2, 3, 4]], [[1, 2, 0, 4]]).tolist() == [0.75]
    assert np.isclose(action_l1(np.ones((1, 2, 3)), np.zeros((1, 2, 3)))[0], 1.0)


def test_fixed_by_input_looks_at_the_pass_input():
    # plain left to right: every token is reached from an all-correct input prefix -> none
    t = traj([1, 9, 9, 9], [1, 2, 8, 8], [1, 2, 3, 7], [1, 2, 3, 4], [1, 2, 3, 4])
    assert fixed_tokens(t, [4], by_input=True).tolist() == [0]
    # right after one pass from a wrong guess: positions 1..3 were predicted with a wrong position before them in
    # the input, but positions 2 and 3 only count for the input-based count (nothing is wrong in row 1)
    t = traj([1, 9, 9, 9], [1, 2, 3, 4], [1, 2, 3, 4])
    assert fixed_tokens(t, [2], by_input=True).tolist() == [2]
    assert fixed_tokens(t, [2]).tolist() == [0]
    # position 3 regained at pass 3 while position 2 of that pass's input is wrong -> counts by input only
    t = traj([1, 9, 9, 9], [1, 7, 8, 4], [1, 2, 8, 5], [1, 2, 3, 4], [1, 2, 3, 4])
    assert fixed_tokens(t, [4], by_input=True).tolist() == [1]
    # the earlier example: both counts agree (2 and 3 reached at pass 1 while 1 is wrong in input and output)
    t = traj([1, 9, 9, 9], [1, 7, 3, 4], [1, 2, 3, 4], [1, 2, 3, 4])
    assert fixed_tokens(t, [3], by_input=True).tolist() == [2]


def test_fixed_by_input_is_a_superset_on_real_jacobi():
    from decoders.jacobi import decode_jacobi
    from models.synthetic import random_model, random_prefix
    model = random_model(seed=3)
    res = decode_jacobi(model, model.prefill(random_prefix(model.cfg, batch=16, seed=3)), model.tokens_per_chunk, seed=0)
    m = decode_metrics(res)
    assert (m["fixed_by_input"] >= m["fixed_tokens"]).all()
