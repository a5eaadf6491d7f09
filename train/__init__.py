"""Training: data collection, windows / batching, the training loop, pretrain / finetune CLIs.

Installed as `motionlm.train` (import it by that name). Submodules are imported lazily so that
`motionlm collect` does not pay for importing the model:

    from motionlm.train.loop import TrainConfig, train
    from motionlm.train.data import Source, WindowIndex
"""
