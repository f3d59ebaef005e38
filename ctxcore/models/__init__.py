"""GP models on BoTorch/GPyTorch: the surrogate ``GP_o(z, θ)``, the solution model ``GP_s(θ)``."""
