"""The paper's experiments on PACS: the accuracy table (Tables III-V) and the SNR / CR / q_b sweeps."""

from .sweeps import run_bits_sweep, run_cr_sweep, run_snr_sweep
from .table import run_table
from .tsne import tsne

__all__ = ["run_table", "run_snr_sweep", "run_cr_sweep", "run_bits_sweep", "tsne"]
