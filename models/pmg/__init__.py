"""PMG: Progressive Motion Generation (Zeng et al., arXiv 2503.13300).

Modules: motion (HumanML3D features), data (datasets), partition (stages), model
(the generator), diffusion (DDPM), sampler (reference progressive UniPC sampler),
text (text encoders), train, export, bundle.
"""
