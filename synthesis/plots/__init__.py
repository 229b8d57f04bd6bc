"""Pictures (matplotlib, Agg backend): compute modules return numbers, these draw them."""

import matplotlib

matplotlib.use("Agg")
