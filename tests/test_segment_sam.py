"""SAM backend plumbing (issue 5): RANDOM weights, so this checks shapes and the interface only -- never the
quality of a mask. A tiny SAM (2-block image encoder) is built from segment-anything's own modules.

segment-anything imports torchvision for two image helpers; PyPI's torchvision does not match this project's
CPU build of torch, so when torchvision is missing the test puts a small stand-in for it (two PIL image helpers) in
sys.modules (test-only: a user of the SAM backend installs torchvision matching their torch)."""

import importlib.util
import sys
import types

import numpy as np
import pytest

if importlib.util.find_spec("segment_anything") is None:
    pytest.skip("the optional segment-anything package is not installed", allow_module_level=True)


def _shim_torchvision() -> None:
    try:
        import torchvision.transforms.functional  # noqa: F401
    except Exception:  # missing or built against another torch
        from PIL import Image

        def module(name: str, **attributes) -> types.ModuleType:
            m = types.ModuleType(name)
            m.__path__ = []  # a package, so that its submodules import
            m.__dict__.update(attributes)
            sys.modules[name] = m
            return m

        def unused(*args, **kwargs):
            raise NotImplementedError("torchvision stand-in: the test does not use the automatic mask generator")

        functional = module(
            "torchvision.transforms.functional",
            to_pil_image=Image.fromarray,
            resize=lambda image, size: image.resize((size[1], size[0]), Image.BILINEAR),
        )
        boxes = module("torchvision.ops.boxes", batched_nms=unused, box_area=unused)  # automatic mask generator's
        transforms = module("torchvision.transforms", functional=functional)
        ops = module("torchvision.ops", boxes=boxes)
        module("torchvision", transforms=transforms, ops=ops)


_shim_torchvision()


@pytest.fixture(scope="module")
def tiny_sam():
    import torch
    from segment_anything.build_sam import _build_sam

    torch.manual_seed(0)
    return _build_sam(
        encoder_embed_dim=32, encoder_depth=2, encoder_num_heads=1, encoder_global_attn_indexes=[1], checkpoint=None
    )


def test_sam_backend_returns_an_image_sized_mask_or_a_clear_refusal(tiny_sam):
    from pipeline.perception.segment import SamSegmenter, SegmentationError

    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)
    depth = np.full((120, 160), 1.0)
    K = np.array([[150.0, 0, 80], [0, 150.0, 60], [0, 0, 1]])
    segmenter = SamSegmenter(model=tiny_sam)
    try:
        mask = segmenter(rgb, depth, K, (80.0, 60.0))
    except SegmentationError as err:  # random weights may well give a mask of nothing or everything
        assert err.reason
    else:
        assert mask.shape == (120, 160) and mask.dtype == bool
    depth[50:70, 70:90] = 0.0
    with pytest.raises(SegmentationError, match="depth hole"):
        segmenter(rgb, depth, K, (80.0, 60.0))


def test_sam_backend_names_a_missing_or_broken_checkpoint(tmp_path):
    from pipeline.perception.segment import SamSegmenter

    with pytest.raises(FileNotFoundError, match="missing.pth"):
        SamSegmenter(checkpoint=tmp_path / "missing.pth")
    broken = tmp_path / "broken.pth"
    broken.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="broken.pth"):
        SamSegmenter(checkpoint=broken)
