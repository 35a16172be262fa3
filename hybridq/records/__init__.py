"""Records: the run folder's files (CSV, TensorBoard, checkpoints), and the plots and GIF drawn
from them."""
