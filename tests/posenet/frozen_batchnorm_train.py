"""``python -m reloc.train`` with every BatchNorm layer normalising by its running statistics, as in
evaluation: the one part of a training step that differs by design between one process and several
(each rank normalises over its share of the batch), held fixed so that tests can compare the rest of
distributed training with one process to float precision. Used by tests/posenet/test_distributed.py."""

import sys

from torch import nn
from torch.nn.modules.batchnorm import _BatchNorm

from reloc import train
from reloc.cli import run_main

_BatchNorm.train = lambda self, mode=True: nn.Module.train(self, False)

if __name__ == "__main__":
    sys.exit(run_main(train.main))
