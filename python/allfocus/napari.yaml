name: allfocus
display_name: allfocus
contributions:
  commands:
    - id: allfocus.read_stack
      python_name: allfocus._napari:napari_get_reader
      title: Read a focal stack
    - id: allfocus.sample_microhand
      python_name: allfocus._napari:sample_microhand
      title: Simulated micro hand
    - id: allfocus.all_in_focus
      python_name: allfocus._napari:all_in_focus
      title: All-in-focus
  readers:
    - command: allfocus.read_stack
      filename_patterns: ["*.tif", "*.tiff"]
      accepts_directories: true
  sample_data:
    - key: microhand
      display_name: Simulated micro hand (allfocus)
      command: allfocus.sample_microhand
  widgets:
    - command: allfocus.all_in_focus
      display_name: All-in-focus
      autogenerate: true
