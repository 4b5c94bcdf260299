"""The ``reduce`` hook over torch.distributed (multi-process sums: tests/test_hmm_distributed.py)."""

import pytest
import torch

from torchlip import distributed
from torchlip.hmm import training


def test_all_reduce_needs_an_initialised_group():
    with pytest.raises(ValueError, match="not initialised"):
        distributed.all_reduce([torch.zeros(2)])


def test_hmm_training_names_the_same_hook():
    assert training.all_reduce is distributed.all_reduce
    assert training.Reduce is distributed.Reduce
