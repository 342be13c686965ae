"""Static matplotlib figures and text tables: the fallbacks of the viewers, loss curves, evaluation charts."""
