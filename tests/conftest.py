"""Suite-wide settings and shared fixtures.

One torch thread: the tests run many small tensor ops, where a second thread costs more in
hand-off than it gains (10-20x slower on a loaded 2-core machine), and CI has two cores.
"""

import copy

import pytest
import torch

torch.set_num_threads(1)


@pytest.fixture(scope="session")
def splatfacto_run_folder():
    """A function laying out a splatfacto run folder as ns-train does, without training:
    `(data, output_dir, **dataparser_settings) -> (config, run_dir, dataparser_outputs)`,
    with config.yml and dataparser_transforms.json written by nerfstudio's own code; the
    caller adds the checkpoint it needs."""

    def write(data, output_dir, **dataparser_settings):
        from nerfstudio.configs.method_configs import method_configs

        config = copy.deepcopy(method_configs["splatfacto"])
        config.pipeline.datamanager.data = data
        for name, value in dataparser_settings.items():
            setattr(config.pipeline.datamanager.dataparser, name, value)
        config.output_dir = output_dir
        config.timestamp = "t0"
        config.set_timestamp()
        config.save_config()
        run = config.get_base_dir()
        parser = copy.deepcopy(config.pipeline.datamanager.dataparser)
        parser.data, parser.load_3D_points = data, False
        outputs = parser.setup().get_dataparser_outputs("train")
        outputs.save_dataparser_transform(run / "dataparser_transforms.json")
        return config, run, outputs

    return write
