"""The layout of a packed rig (mode (b) of the sweep: one float64 row per camera, read by the
reference and the kernels alike; :func:`fastsweep.reference.sweep.pack_rig` writes it). It
imports nothing, so the argument checks, the reference and the kernels can all share it."""

# Columns of a row:
MODEL, RVEC, T, R, MAX_FOV, THETA_MAX, STRIDE, IMAGE_SIZE, PIXELS, DIVISORS, INTRINSICS, NCOEF, COEF = (
    0, 1, 4, 7, 16, 17, 18, 19, 21, 22, 24, 29, 30)
OCAM, KANNALA_BRANDT = 0, 1
# PIXELS: the feature-pixel convention, FEATURE_PIXELS.index(name); DIVISORS, two values (d_u, d_v):
# image pixel (u, v) is feature pixel (u/d_u, v/d_v) (fastsweep.geometry.feature_pixel_divisors).
# INTRINSICS, five values: OCam (c, d, e, row_c, col_c); Kannala–Brandt (fx, fy, cx, cy, alpha).
# COEF: the projection polynomial ascending, zero-padded to the rig's longest: OCam's inv_poly
# a_0..a_n (ρ(θ)); Kannala–Brandt's θ_d(θ) = [0, 1, 0, k1, 0, k2, 0, k3, 0, k4]. Horner over
# zero-padded leading coefficients gives bit-for-bit the unpadded value.
FEATURE_PIXELS = ("centre", "omnimvs")
# What a SphericalSweep's state_dict saves: the rows without PIXELS and DIVISORS (the convention is
# the module's argument, in net.config), INTRINSICS at SAVED_INTRINSICS: the layout checkpoints
# had before the convention existed, so old and new checkpoints load alike.
SAVED_INTRINSICS = 21
