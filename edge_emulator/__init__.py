"""edge_emulator: a distributed emulator of semantic edge inference systems (DASEIN).

K IoT cameras encode their view of a scene (E_SRE + E_CCE), send the features over a noisy
link (analog AWGN or a digital modem) and an edge server decodes the class. DASEIN adapts a
source-trained system to a new domain and a new SNR without target labels.
"""

__version__ = "0.1.0"
