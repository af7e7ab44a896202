"""One module per DAG node; importing this package registers them all (`status` lists them in DAG
order, which `pipeline.stage.dag_order` derives from each stage's declared upstream stages).

Stage modules import what pulls in torch, diffusers, Ray or matplotlib inside the functions that
use it (the workers, the training loops, evaluate's run): every CLI command imports `stages`,
which then takes half a second instead of eight."""

from . import (  # noqa: F401, I001 — imported for their registration, listed in DAG order
    decode,
    render,
    encode,
    finetune,
    extract,
    train_decoder,
    predict,
    evaluate,
    export,
    infer,
    validate,
)
