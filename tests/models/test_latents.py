"""Latent samplers draw from the distributions they are given (chi-square goodness of fit).

A sampler that ignores its probabilities (e.g. one whose Gumbel noise is NaN, so argmax is always
class 0) passes every shape and finiteness check; these tests catch it.
"""

import pytest
import torch
from scipy import stats

from mvd_pipeline.models.rssm import CategoricalLatent, GaussianLatent


@pytest.mark.parametrize("probs", [[0.0, 0.1, 0.2, 0.7, 0.0, 0.0], [0.5, 0.25, 0.125, 0.0625, 0.03125, 0.03125]])
def test_categorical_sample_frequencies_match_the_probabilities(probs):
    torch.manual_seed(0)
    latent = CategoricalLatent(stoch=4, classes=6, unimix=0.0)
    p = torch.tensor(probs).expand(5000, 4, 6).contiguous()
    sample = latent.sample((p,)).unflatten(-1, (4, 6))
    counts = sample.sum((0, 1)).double()  # 20,000 draws
    assert counts.sum() == 20_000
    support = torch.tensor(probs) > 0
    assert counts[~support].sum() == 0, "a class of probability 0 was drawn"
    expected = torch.tensor(probs, dtype=torch.float64)[support] * 20_000
    chi2, pvalue = stats.chisquare(counts[support].numpy(), expected.numpy())
    assert pvalue > 1e-3, (counts.tolist(), chi2)


def test_categorical_samples_follow_each_variable_and_batch_row():
    """Different rows and variables have different distributions; each is sampled from its own."""
    torch.manual_seed(1)
    latent = CategoricalLatent(stoch=3, classes=4, unimix=0.0)
    p = torch.softmax(3 * torch.randn(2, 3, 4), -1)
    draws = torch.stack([latent.sample((p,)).unflatten(-1, (3, 4)) for _ in range(4000)])
    frequency = draws.mean(0)
    torch.testing.assert_close(frequency, p, atol=0.03, rtol=0)


def test_gaussian_sample_moments_match():
    torch.manual_seed(2)
    latent = GaussianLatent(stoch=3, min_std=0.1)
    mean, std = torch.tensor([0.0, 2.0, -1.0]), torch.tensor([1.0, 0.5, 3.0])
    draws = latent.sample((mean.expand(40_000, 3), std.expand(40_000, 3)))
    torch.testing.assert_close(draws.mean(0), mean, atol=0.05, rtol=0)
    torch.testing.assert_close(draws.std(0), std, atol=0.05, rtol=0)
