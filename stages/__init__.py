"""One module per DAG node; importing this package registers them all, in DAG order."""

from . import (
    decode,  # noqa: F401
    encode,  # noqa: F401
    evaluate,  # noqa: F401
    extract,  # noqa: F401
    finetune,  # noqa: F401
    predict,  # noqa: F401
    render,  # noqa: F401
    train_decoder,  # noqa: F401
    validate,  # noqa: F401
)
