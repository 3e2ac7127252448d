"""The compiled graph segmentation (cot_stereo_ros.segmentation) gives scikit-image's segments."""
from __future__ import annotations

import numpy as np
import pytest
from skimage import data
from skimage.segmentation import felzenszwalb as reference

from cot_stereo_ros.segmentation import felzenszwalb


@pytest.mark.parametrize("scale, sigma, min_size", [(100, 0.8, 25), (20, 0.5, 5), (400, 1.5, 60)])
def test_the_labels_are_scikit_images_on_a_photograph(scale, sigma, min_size):
    image = data.astronaut()[100:196, 150:278]  # 96x128: a face, hair, a flag's edge
    ours = felzenszwalb(image, scale, sigma, min_size)
    theirs = reference(image, scale=scale, sigma=sigma, min_size=min_size)
    assert ours.dtype == np.int64 and ours.shape == image.shape[:2]
    assert ours.max() > 3  # a real segmentation, not one region
    np.testing.assert_array_equal(ours, theirs)


def test_the_labels_are_scikit_images_on_a_grey_image():
    image = data.camera()[200:280, 180:300]
    np.testing.assert_array_equal(felzenszwalb(image, 100, 0.8, 25),
                                  reference(image, scale=100, sigma=0.8, min_size=25, channel_axis=None))


@pytest.mark.parametrize("shape", [(1, 1, 3), (1, 9, 3), (7, 1, 3), (2, 2)])
def test_tiny_images_are_segmented(shape):
    image = np.random.default_rng(0).integers(0, 256, shape).astype(np.uint8)
    labels = felzenszwalb(image, 100, 0.8, 25)
    assert labels.shape == shape[:2]
    np.testing.assert_array_equal(np.unique(labels), np.arange(labels.max() + 1))  # labels 0..n-1
    np.testing.assert_array_equal(labels, reference(image, scale=100, sigma=0.8, min_size=25,
                                                    channel_axis=None if len(shape) == 2 else -1))


@pytest.mark.parametrize("image", [np.zeros((8, 8, 3), np.float32), np.zeros((2, 8, 8, 3), np.uint8),
                                   np.zeros((0, 8, 3), np.uint8)])
def test_bad_images_are_refused(image):
    with pytest.raises(ValueError, match="felzenszwalb needs"):
        felzenszwalb(image, 100, 0.8, 25)
