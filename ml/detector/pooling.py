"""RoIAlign over the FPN levels on two cores, for the same tensor.

torchvision's CPU ``roi_align`` kernel runs on one thread, whatever ``torch.get_num_threads()``
says (0.099 s for 600 RoIs of 256 channels with 1 thread and with 2, on this 2-core machine).
In a judgement of 164 ETH-80 gate images it took 4.2 s of 12.7 while the other core waited
(cProfile, 2026-12-25). :class:`ThreadedMultiScaleRoIAlign` pools the batch's images in two
halves at once, one of them in a helper thread (torch's operators let go of the GIL), and
concatenates the halves in order: each RoI is pooled from its own image's maps alone, so the
result is torchvision's, bit for bit (``tests/ml/detector/test_pooling.py``).

It splits only an inference's pooling on the CPU, with two threads or more, a batch of two
images or more and :data:`MIN_SPLIT_BOXES` boxes: nothing recorded for autograd (a training
step pools as torchvision does), nothing traced, scripted or exported.
"""

from __future__ import annotations

import functools
from concurrent.futures import ThreadPoolExecutor
from itertools import accumulate

import torch
from torch import Tensor
from torchvision.ops import MultiScaleRoIAlign

from ml.detector.heads import exporting

MIN_SPLIT_BOXES = 64  # fewer: handing half to a thread saves less than it costs (~0.1 ms)


@functools.cache
def _helper() -> ThreadPoolExecutor:
    """The one thread that pools the second halves (made at the first split)."""
    return ThreadPoolExecutor(max_workers=1, thread_name_prefix="roi-align")


def split_point(counts: list[int]) -> int:
    """The index ``i`` in ``1 .. len(counts) - 1`` that parts ``counts`` (boxes per image) into
    the two most even halves ``counts[:i]``, ``counts[i:]``."""
    total = sum(counts)
    sums = list(accumulate(counts))[:-1]
    return 1 + min(range(len(sums)), key=lambda i: abs(total - 2 * sums[i]))


class ThreadedMultiScaleRoIAlign(MultiScaleRoIAlign):
    """:class:`torchvision.ops.MultiScaleRoIAlign` whose inference pools two halves of the
    batch at once. Same arguments, inputs and output: ``x`` the FPN maps ``{name: [N, C, H, W]}``,
    ``boxes`` N tensors ``[n_i, 4]`` (x1, y1, x2, y2 in the resized image's pixels),
    ``image_shapes`` N ``(height, width)``; returns ``[sum n_i, C, k, k]`` in the boxes' order."""

    def forward(self, x: dict[str, Tensor], boxes: list[Tensor],
                image_shapes: list[tuple[int, int]]) -> Tensor:
        if not self._splits(x, boxes):
            return super().forward(x, boxes, image_shapes)
        cut = split_point([len(b) for b in boxes])
        inference = torch.is_inference_mode_enabled()

        def pool(lo: int, hi: int | None) -> Tensor:
            # grad and inference mode are per thread: the helper's must be the caller's
            with torch.no_grad(), torch.inference_mode(inference):
                return super(ThreadedMultiScaleRoIAlign, self).forward(
                    {k: v[lo:hi] for k, v in x.items()}, boxes[lo:hi], image_shapes[lo:hi])

        second = _helper().submit(pool, cut, None)
        first = pool(0, cut)
        return torch.cat([first, second.result()])

    def _splits(self, x: dict[str, Tensor], boxes: list[Tensor]) -> bool:
        return (self.scales is not None  # the first call sets them from the whole batch
                and len(boxes) >= 2 and sum(len(b) for b in boxes) >= MIN_SPLIT_BOXES
                and not torch.is_grad_enabled() and torch.get_num_threads() >= 2
                and all(v.device.type == "cpu" for v in x.values()) and not exporting())
