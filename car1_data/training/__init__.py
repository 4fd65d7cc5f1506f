"""What training reads: the dataset, loader, augmentation, device-side images, pictures."""
