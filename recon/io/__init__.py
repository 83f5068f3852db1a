"""File formats: the COLMAP database, images and EXIF, atomic JSON/text writes."""
