"""``ambfpp demo``: added to the ``ambfpp`` command through the ``ambfpp.commands`` entry point
(pyproject.toml), as ``ambf_plugin`` adds ``plugin``, so :mod:`pipelines.cli` never imports the
demo (which runs ``ambfpp`` commands in-process through :func:`pipelines.cli.main`). Nothing here
imports more than argparse until the handler runs."""


def _demo(args):
    from .demo import main_text, run_demo
    print(main_text(run_demo(args.out, session_dir=args.session, echo=lambda m: print(m, flush=True))))


def register(sub) -> None:
    """Add ``demo`` to the ``ambfpp`` subparsers ``sub`` (an argparse ``_SubParsersAction``)."""
    demo = sub.add_parser("demo", help="the whole chain on the sample rig session, with a report against ground truth")
    demo.add_argument("--out", default="out/demo", help="report folder, replaced (default: out/demo)")
    demo.add_argument("--session", help="a sample session folder (default: the cached one, made on first use; "
                      "cache folder: $AMBFPP_CACHE, datasets/.cache in a checkout, else ~/.cache/ambfpp)")
    demo.set_defaults(func=_demo)
