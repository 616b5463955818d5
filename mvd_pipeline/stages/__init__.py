"""The pipeline's stages, one public entry each: collect (simulator -> dataset), pretrain (dataset ->
checkpoint), finetune (checkpoint + simulator -> checkpoint and more dataset), evaluate (checkpoint +
simulator -> returns), and reproduce (the Table 1 grid of them). Only this layer plays episodes."""
