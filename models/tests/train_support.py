"""What the training tests share: a synthetic dataset, one torch thread, the tiny config."""

from __future__ import annotations

import json

import pytest
import torch

from pmg import data as pdata
from pmg.config import configs_dir, load_config


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    pdata.write_synthetic_dataset(root, n_clips=24, seed=0)
    return root


@pytest.fixture(autouse=True)
def one_thread():
    # two shared cores: intra-op threads spin against each other (40x slower LayerNorm)
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def tiny_cfg(**train):
    cfg = load_config(configs_dir() / "tiny.toml")
    for k, v in train.items():
        setattr(cfg.train, k, v)
    return cfg


def read_log(run):
    return [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
