"""After pretraining: linear probing, few-shot fine-tuning, the corrupted benchmark, and the
metrics they report."""
