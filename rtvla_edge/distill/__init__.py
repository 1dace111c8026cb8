"""Distillation of the RT-VLA student from a frozen SimLingo teacher (paper Sec. 3.3-3.5).

    data.py        the training-sample contract, a synthetic data set, the shard folder format
    features.py    what each model contributes: teacher V^T/Q^T/waypoints, text logits of both
    projections.py phi_v, phi_q: student widths -> teacher width
    alignment.py   per-sample alignment of the answer spans under different prompt prefixes
    losses.py      the paper's losses, one pure function each, and L_driving / L_language
    schedule.py    which parameters each stage trains
    steps.py       the loss one training step computes, per stage
    trainer.py     the loop: optimiser, periodic atomic checkpoints, resumption
"""
