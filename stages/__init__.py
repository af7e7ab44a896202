"""One module per DAG node; importing this package registers them all (`status` lists them in DAG
order, which `pipeline.stage.dag_order` derives from each stage's declared upstream stages)."""

from . import (  # noqa: F401, I001 — imported for their registration, listed in DAG order
    decode,
    render,
    encode,
    finetune,
    extract,
    train_decoder,
    predict,
    evaluate,
    validate,
)
