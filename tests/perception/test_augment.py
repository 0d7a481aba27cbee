import numpy as np
import pytest
import torch

from perception.augment import PhotometricJitter, training_batch
from perception.preprocess import Preprocessor


def _batch(n=16, h=12, w=20):
    return torch.rand((n, 3, h, w), generator=torch.Generator().manual_seed(0))


def test_the_same_generator_seed_jitters_the_same_images_the_same_way():
    x = _batch()
    j = PhotometricJitter(p=0.5)
    a = j(x, torch.Generator().manual_seed(3))
    b = j(x, torch.Generator().manual_seed(3))
    c = j(x, torch.Generator().manual_seed(4))
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert not torch.equal(a, c)
    assert a.shape == x.shape and a.min() >= 0 and a.max() <= 1


def test_only_picked_images_change_and_the_input_is_left_alone():
    x = _batch(n=64)
    before = x.clone()
    out = PhotometricJitter(p=0.5)(x, torch.Generator().manual_seed(1))
    torch.testing.assert_close(x, before, rtol=0, atol=0)
    changed = (out - x).abs().flatten(1).amax(dim=1) > 0
    assert 16 < int(changed.sum()) < 48  # about half of 64
    assert torch.equal(PhotometricJitter(p=0.0)(x, torch.Generator().manual_seed(1)), x)
    assert bool(((PhotometricJitter(p=1.0)(x, torch.Generator().manual_seed(1)) - x).abs().flatten(1)
                 .amax(dim=1) > 0).all())


def test_a_darkening_range_darkens_and_keeps_the_frame_recognizable():
    x = _batch(n=8)
    dark = PhotometricJitter(p=1.0, brightness=(0.5, 0.5), contrast=(1, 1), saturation=(1, 1), gamma=(1, 1),
                             channel_gain=(1, 1), noise_sigma=(0, 0))(x, torch.Generator().manual_seed(0))
    torch.testing.assert_close(dark, x * 0.5)


def test_the_settings_are_checked_and_round_trip():
    j = PhotometricJitter(p=0.25, gamma=(0.8, 1.2))
    assert PhotometricJitter.from_dict(j.to_dict()) == j
    for bad in (dict(p=1.5), dict(brightness=(0.0, 1.0)), dict(contrast=(1.2, 1.1)), dict(noise_sigma=(-0.1, 0.1))):
        with pytest.raises(ValueError):
            PhotometricJitter(**bad)
    with pytest.raises(ValueError, match="batch"):
        PhotometricJitter()(torch.rand(3, 8, 8), torch.Generator())


def test_a_training_batch_is_the_normalized_images_jittered_by_its_key_only():
    images = np.random.default_rng(0).integers(0, 256, size=(8, 18, 32, 3), dtype=np.uint8)
    pre = Preprocessor(height=18, width=32, mean=(0.4, 0.5, 0.6), std=(0.2, 0.25, 0.3))
    clean = torch.from_numpy(pre.normalize(images))
    torch.testing.assert_close(training_batch(None, images, pre, (0, 1, 7)), clean, rtol=0, atol=0)
    # no image picked: the same standardization as the model's input contract, within float rounding
    torch.testing.assert_close(training_batch(PhotometricJitter(p=0.0), images, pre, (0, 1, 7)), clean)
    jitter = PhotometricJitter(p=1.0)
    a = training_batch(jitter, images, pre, (0, 1, 7))
    assert a.shape == clean.shape and a.dtype == torch.float32
    torch.testing.assert_close(training_batch(jitter, images, pre, (0, 1, 7)), a, rtol=0, atol=0)
    assert not torch.equal(training_batch(jitter, images, pre, (0, 2, 7)), a)
    assert (a - clean).abs().flatten(1).amax(dim=1).min() > 0.01
