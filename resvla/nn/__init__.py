"""Networks: backbones (observation → condition tokens), the intent anchor, the flow expert."""
