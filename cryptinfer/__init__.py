"""cryptinfer: mechanics of epithelial crypts in PyTorch.

3D vertex model with triangulated cell faces relaxed by a preconditioned Newton-CG solver,
and axisymmetric monolayer stress microscopy. Units: micrometres, nanonewtons (tension in
mN/m = nN/um, stress in kPa = nN/um^2). See README.md and docs/physics.md.
"""
__version__ = "0.1.0"
