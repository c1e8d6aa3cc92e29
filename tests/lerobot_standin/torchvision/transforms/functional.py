"""``torchvision.transforms.functional``: imported (not called) by ``lerobot.processor.hil_processor``, which
every ``lerobot.robots`` import loads; its image functions are not provided, so a call fails loudly."""


def __getattr__(name: str):
    raise AttributeError(f"torchvision.transforms.functional.{name} is not part of the torchvision stand-in")
