"""The labeler role: scripted teachers and the human labeling web page."""
