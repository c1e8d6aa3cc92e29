"""Pure-PyTorch Point Transformer V3 (Sonata/Concerto v3m2): point batch, encoder/decoder, checkpoint loader."""
