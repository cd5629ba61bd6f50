"""Pure-tensor networks: the Wan2.2 DiT, the Wan2.2 VAE and the SV-WAM action path built on them."""
