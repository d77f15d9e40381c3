"""A ``torch.utils.data.IterableDataset`` over the service's batch stream (imports torch)."""

from __future__ import annotations

import os
from typing import Any, Dict, Iterator, Optional

import torch
import torch.utils.data

from . import Client, to_numpy

__all__ = ["BatchDataset", "to_tensors"]


def to_tensors(batch) -> Dict[str, Any]:
    """The batch's columns as tensors (``torch.from_numpy``: no copy where pyarrow gave
    none); string columns stay numpy arrays of str."""
    out = {}
    for name, array in to_numpy(batch).items():
        if array.dtype == object:
            out[name] = array
        else:
            if not array.flags.writeable:
                # Arrow buffers are read-only; torch shares them all the same.
                import warnings
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", UserWarning)
                    out[name] = torch.from_numpy(array)
            else:
                out[name] = torch.from_numpy(array)
    return out


def _distributed() -> tuple[int, int]:
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return int(os.environ.get("RANK", "0")), int(os.environ.get("WORLD_SIZE", "1"))


class BatchDataset(torch.utils.data.IterableDataset):
    """One epoch of training batches (already batched: use ``DataLoader(batch_size=None)``).

    The rank and world size come from ``torch.distributed`` (or ``RANK`` / ``WORLD_SIZE``);
    ``DataLoader`` workers split each rank's share again, so every batch is read once. The
    batches delivered are counted: ``state_dict()`` saved with a checkpoint and given back
    with ``load_state_dict()`` resumes the epoch from the next batch.
    """

    def __init__(self, client: Client, spec: Dict[str, Any], *, epoch: int = 0,
                 version: Optional[int] = None, rank: Optional[int] = None,
                 world_size: Optional[int] = None, start_batch: int = 0, tensors: bool = True):
        super().__init__()
        self.client = client
        self.spec = dict(spec)
        self.epoch = epoch
        self.version = version
        detected = _distributed()
        self.rank = detected[0] if rank is None else rank
        self.world_size = detected[1] if world_size is None else world_size
        self.start_batch = start_batch
        self.delivered = 0
        self.tensors = tensors

    def state_dict(self) -> Dict[str, int]:
        return {"epoch": self.epoch, "start_batch": self.start_batch + self.delivered}

    def load_state_dict(self, state: Dict[str, int]) -> None:
        self.epoch = state["epoch"]
        self.start_batch = state["start_batch"]
        self.delivered = 0

    def __iter__(self) -> Iterator[Any]:
        info = torch.utils.data.get_worker_info()
        workers, worker = (1, 0) if info is None else (info.num_workers, info.id)
        # Worker w of rank r is shard r * workers + w of world_size * workers: the shards
        # still cover the epoch once. `start_batch` counts this rank's batches, so each
        # worker skips its part of them.
        shard_rank = self.rank * workers + worker
        shard_world = self.world_size * workers
        start = (self.start_batch + workers - 1 - worker) // workers
        for batch in self.client.batches(self.spec, version=self.version, epoch=self.epoch,
                                         rank=shard_rank, world_size=shard_world, start_batch=start):
            self.delivered += 1
            yield to_tensors(batch) if self.tensors else batch
