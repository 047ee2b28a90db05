"""The versioned on-disk episode store and the media codecs it uses."""
