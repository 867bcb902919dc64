"""Video: frame sources (image folders, video files, bag topics) and deinterlacing."""
