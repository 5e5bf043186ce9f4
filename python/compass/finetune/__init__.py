"""Fine-tuning tasks on top of pretrained encoders: vehicle steering (racing) and drone
velocity; ``python -m compass.finetune TASK``."""
