"""The paper's experiments on PACS: the accuracy table (Tables III-V) and the SNR / CR / q_b sweeps."""
