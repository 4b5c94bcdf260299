"""The ``reduce`` hook over torch.distributed (multi-process sums: tests/test_hmm_distributed.py)."""

import pytest
import torch

import torchlip.hmm
from torchlip import distributed


def test_all_reduce_needs_an_initialised_group():
    with pytest.raises(ValueError, match="not initialised"):
        distributed.all_reduce([torch.zeros(2)])


def test_the_hmm_package_names_the_same_hook():
    assert torchlip.hmm.all_reduce is distributed.all_reduce
