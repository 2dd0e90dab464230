"""The dashboard's panels, one module each: model, feedback, feedforward, scan, image, paper."""
