"""Objects from a prediction: the pixel-grid mesh, the point cloud, their materials, and PLY /
glTF export."""
