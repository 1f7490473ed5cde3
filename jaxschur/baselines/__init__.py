"""Baselines of the paper's tables, trained and sampled through the same data, frames and motion files.

mdm.py   MDM (Tevet et al. 2022, "Human Motion Diffusion Model"): a transformer-encoder x0 denoiser
         over the frame sequence with classifier-free guidance and DDIM sampling
cli.py   `python -m jaxschur mdm train|generate`
"""
