"""AX = XB: the new mean, the Batch family, Kronecker and OpenCV's methods, on motions or on pose pairs."""
