"""`python -m motionlm.cli COMMAND ...`: the `motionlm` command without its console script,
e.g. what torchrun starts in every process (`torchrun --nproc_per_node 2 -m motionlm.cli
pretrain --data DIR --out RUN`)."""

from motionlm.cli import main

raise SystemExit(main())
