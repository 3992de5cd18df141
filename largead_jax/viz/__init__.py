"""Pictures: camera overlays, bird's-eye views, and what each job draws (job_pictures)."""
