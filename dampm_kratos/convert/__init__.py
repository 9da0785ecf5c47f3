"""Algorithm 2: depth-averaged columns into fully 3D material points (and back), chunked over ranks."""
from .columns_to_points import ConvertOptions, convert_columns, points_per_column
from .inverse import points_to_columns

__all__ = ["ConvertOptions", "convert_columns", "points_per_column", "points_to_columns"]
