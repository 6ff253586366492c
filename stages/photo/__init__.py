"""The photo route (the paper's frontal + side photos): frontal feature points, profile curvature landmarks,
fusion, fitting."""
