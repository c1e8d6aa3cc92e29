"""A checkpoint's processor in the data room, one module per job.

:class:`~pointact.policy.processor.ProcessorConfig` (torch-free) describes raw observation ->
policy batch -> action. Here it is

- built at the start of training (:mod:`.build`: :func:`build_processor`, checked against the
  episode store),
- turned into the per-sample transforms and applied to raw observations (:mod:`.transforms`:
  :func:`processor_transforms`, :class:`Preprocessor`),
- written into and read from checkpoint directories (:mod:`.io`: :func:`write_processor`,
  :func:`load_processor`).

A loaded checkpoint that acts is :class:`pointact.data.inference.InferencePolicy`.
"""

from pointact.data.processor.build import build_processor
from pointact.data.processor.io import load_processor, write_processor
from pointact.data.processor.transforms import Preprocessor, processor_transforms

__all__ = ["Preprocessor", "build_processor", "load_processor", "processor_transforms", "write_processor"]
