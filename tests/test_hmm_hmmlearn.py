"""Parity with hmmlearn (float64): same parameters -> same score, posteriors and state log-likelihoods."""

import numpy as np
import pytest
import torch

hmm = pytest.importorskip("hmmlearn.hmm")

from torchlip.functional.hmm import diag_gmm_log_likelihood, forward_backward, viterbi  # noqa: E402
from torchlip.hmm import GaussianMixturePool  # noqa: E402


def random_params(S, M, D, seed, left_to_right=False):
    rng = np.random.default_rng(seed)
    start = rng.dirichlet(np.ones(S))
    trans = rng.dirichlet(np.ones(S), size=S)
    if left_to_right:
        trans = np.triu(trans) * (np.arange(S)[None, :] <= np.arange(S)[:, None] + 1)
        trans /= trans.sum(1, keepdims=True)
        start = np.eye(S)[0]
    means = rng.normal(size=(S, M, D)) * 2
    covars = rng.uniform(0.3, 2.0, size=(S, M, D))
    weights = rng.dirichlet(np.ones(M), size=S)
    return start, trans, means, covars, weights


def sample(S, D, lengths, seed):
    rng = np.random.default_rng(seed + 100)
    return [rng.normal(size=(L, D)) * 2 for L in lengths]


@pytest.mark.parametrize("seed", range(3))
def test_gaussian_hmm_parity(seed):
    S, D = 4, 3
    start, trans, means, covars, _ = random_params(S, 1, D, seed)
    ref = hmm.GaussianHMM(n_components=S, covariance_type="diag", implementation="log")
    ref.startprob_, ref.transmat_, ref.means_, ref.covars_ = start, trans, means[:, 0], covars[:, 0]
    lengths = [17, 9, 23]
    seqs = sample(S, D, lengths, seed)
    X = np.concatenate(seqs)
    pool = GaussianMixturePool(S, 1, D, dtype=torch.float64)
    with torch.no_grad():
        pool.means.copy_(torch.from_numpy(means))
        pool.log_variances.copy_(torch.from_numpy(np.log(covars)))
    T = max(lengths)
    x = torch.zeros(len(lengths), T, D, dtype=torch.float64)
    for b, s in enumerate(seqs):
        x[b, : len(s)] = torch.from_numpy(s)
    em = pool(x)
    ref_ll = ref._compute_log_likelihood(X)
    for b, s in enumerate(seqs):
        off = sum(lengths[:b])
        np.testing.assert_allclose(em[b, : len(s)].detach().numpy(), ref_ll[off : off + len(s)], rtol=1e-10, atol=1e-9)
    logA = torch.from_numpy(np.log(trans))
    logpi = torch.from_numpy(np.log(start))
    fb = forward_backward(em.detach(), logA, logpi, torch.tensor(lengths))
    np.testing.assert_allclose(float(fb.log_likelihood.sum()), ref.score(X, lengths), rtol=1e-10)
    for b, s in enumerate(seqs):
        score, post = ref.score_samples(s)
        np.testing.assert_allclose(float(fb.log_likelihood[b]), score, rtol=1e-10)
        np.testing.assert_allclose(fb.state_posteriors[b, : len(s)].numpy(), post, atol=1e-6)
        vscore, vpath = ref.decode(s, algorithm="viterbi")
        v = viterbi(em[b : b + 1, : len(s)].detach(), logA, logpi)
        np.testing.assert_allclose(float(v.best_log_likelihood[0]), vscore, rtol=1e-10)
        np.testing.assert_array_equal(v.paths[0].numpy(), vpath)


@pytest.mark.parametrize("left_to_right", [False, True])
def test_gmm_hmm_parity(left_to_right):
    S, M, D = 5, 2, 6
    start, trans, means, covars, weights = random_params(S, M, D, 7, left_to_right)
    ref = hmm.GMMHMM(n_components=S, n_mix=M, covariance_type="diag", implementation="log")
    ref.startprob_, ref.transmat_ = start, trans
    ref.means_, ref.covars_, ref.weights_ = means, covars, weights
    lengths = [30, 12]
    seqs = sample(S, D, lengths, 7)
    X = np.concatenate(seqs)
    x = torch.zeros(2, 30, D, dtype=torch.float64)
    x[0], x[1, :12] = torch.from_numpy(seqs[0]), torch.from_numpy(seqs[1])
    em = diag_gmm_log_likelihood(
        x, torch.from_numpy(means), torch.from_numpy(np.log(covars)), torch.from_numpy(np.log(weights))
    )
    with np.errstate(divide="ignore"):
        logA, logpi = torch.from_numpy(np.log(trans)), torch.from_numpy(np.log(start))
    fb = forward_backward(em, logA, logpi, torch.tensor(lengths))
    np.testing.assert_allclose(float(fb.log_likelihood.sum()), ref.score(X, lengths), rtol=1e-10)
    for b, s in enumerate(seqs):
        _, post = ref.score_samples(s)
        np.testing.assert_allclose(fb.state_posteriors[b, : len(s)].numpy(), post, atol=1e-6)
    if left_to_right:  # the banded fast path gives the same numbers
        K = 2
        band = torch.full((S, K), float("-inf"), dtype=torch.float64)
        for k in range(K):
            band[: S - k, k] = torch.diagonal(logA, k)
        fbb = forward_backward(em, band, logpi, torch.tensor(lengths), banded=True)
        np.testing.assert_allclose(fbb.log_likelihood.numpy(), fb.log_likelihood.numpy(), rtol=1e-12)
        np.testing.assert_allclose(fbb.state_posteriors.numpy(), fb.state_posteriors.numpy(), atol=1e-12)
