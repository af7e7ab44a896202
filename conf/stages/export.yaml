# The trained-model bundle: python -m pipeline run stage=export  ->  ${paths.root}/model/${decoder.tap}/
# (decoder weights, the fine-tuned VACE branch when fine-tuning ran, the prompt embedding and
# bundle.json; stages/export.py). One folder per tap, so that a sweep over decoder.tap exports
# every tap's bundle without one refusing the next. `infer` loads it with infer.model=PATH.
dataset_part: null   # a composed dataset whose parts differ in segment length/preprocessing: which one inference follows
