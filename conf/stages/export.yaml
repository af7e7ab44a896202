# The trained-model bundle: python -m pipeline run stage=export  ->  ${paths.root}/model/
# (decoder weights, the fine-tuned VACE branch when fine-tuning ran, the prompt embedding and
# bundle.json; stages/export.py). `infer` loads it with infer.model=PATH.
dataset_part: null   # a composed dataset whose parts differ in segment length/preprocessing: which one inference follows
