"""Encoder pre-training for LeaderboardLite (paper §3.1, docs/reference.md §4-§5).

    pool.py        on-disk image pool (sharded, crash-safe, memory-mapped) + Dataset, ImageFolder reader
    collect.py     autopilot drives train towns/weathers only -> pool      python -m pretraining.collect
    dino/          DINO loss, head, multi-crop transform, trainer            python -m pretraining.dino
    vpr/           GeM, triplet loss, mining, Recall@K, trainer              python -m pretraining.vpr
    supervised.py  classification (ImageFolder or scene classes)            python -m pretraining.supervised
    schedules.py   cosine / warm-up schedules as pure functions of the step
    throughput.py  DINO vs supervised images/s of the same backbone
Each trainer writes OUT/encoder.pth, loaded by agents.encoders.make_encoder(method, arch, weights=...).
"""
