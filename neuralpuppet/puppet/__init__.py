"""The layered deformable puppet (paper section 3.1)."""

from neuralpuppet.puppet.model import PUPPET_FORMAT_VERSION, Puppet, load_puppet, save_puppet

__all__ = ["PUPPET_FORMAT_VERSION", "Puppet", "load_puppet", "save_puppet"]
