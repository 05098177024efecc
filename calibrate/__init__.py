"""calibrate: fit the Smagorinsky constant (and XSPH epsilon) of jaxsph to front data."""
