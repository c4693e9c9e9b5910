"""What a run writes besides its arrays: recordings, figures and video overlays."""
